"""Reading a user's YAML file with one-line errors that name it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from tooltipnet.errors import InputError


def read_yaml_file(path: str | Path) -> Any:
    """The parsed document of a YAML (or JSON) file; :class:`InputError` naming the file if it is missing,
    unreadable or malformed."""
    path = Path(path)
    try:
        return yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    except yaml.YAMLError as exc:
        raise InputError(f"{path}: malformed YAML ({' '.join(str(exc).split())})") from None
