"""Reading JSON files and turning pydantic errors into one line that names the field."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import ValidationError


def describe(source: str, err: ValidationError) -> str:
    """``<source>: <dotted.field.path>: <message>`` for the first error."""
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "(top level)"
    return f"{source}: {where}: {first['msg']}"


def read_json_object(path: Path, error: type[Exception]) -> dict:
    """The JSON object in ``path``; anything else raises ``error`` with a one-line reason."""
    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise error(f"{path}: cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise error(f"{path}: not valid JSON: {err.msg} at line {err.lineno}") from None
    if not isinstance(data, dict):
        raise error(f"{path}: top level must be a JSON object")
    return data
