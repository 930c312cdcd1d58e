"""Reading a user's YAML or JSON file with one-line errors that name it."""

from __future__ import annotations

import json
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


def read_json_file(path: str | Path, what: str = "JSON file", missing: str = "no such file") -> Any:
    """The parsed document of a JSON file; :class:`InputError` naming the file (``what`` it should be) if it is
    missing (``missing`` says so), unreadable or malformed."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: {missing}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable {what} ({exc})") from None
