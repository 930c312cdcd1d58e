"""Test-session set-up.

torch is imported first: importing it (its triton import) after the simulator's EGL context and libraries are
loaded segfaulted on the build machine, e.g. ``pytest tests/test_instances.py tests/test_demo.py``. The whole
suite runs in file order, where a torch test comes first; a selection of files need not.
"""

import torch  # noqa: F401
