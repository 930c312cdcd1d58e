"""The one exception a user sees as a clean one-line message.

Library code raises :class:`TooltipnetError` (or a subclass) for bad input it can explain; the command line
prints its message on stderr in one line and exits non-zero instead of showing a traceback.
"""


class TooltipnetError(Exception):
    """Bad input or a state the user can fix; the message names the file, frame or option at fault."""


class InputError(TooltipnetError):
    """A file, value or option that cannot be used as given."""
