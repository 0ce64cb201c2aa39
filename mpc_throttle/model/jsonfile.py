"""Strict reading of the project's small JSON files (parameters, loop.json, calibration.json).

One reader so that every bad file gives one clear line naming the file, whatever is wrong with it:
missing, a directory, unreadable, too large, not UTF-8 (a UTF-8 byte-order mark is accepted), not
JSON, a duplicate key, an integer of hundreds of digits, NaN/Infinity, nesting too deep, or not an
object.  Quoted values are cut (:func:`short`) so a 10 MB key is not echoed whole.
"""

from __future__ import annotations

import json
import os
from typing import Any

__all__ = ["read_json_object", "parse_json_object", "short", "MAX_JSON_BYTES"]

#: The largest JSON file accepted [bytes]: a parameter set is < 1 kB, a loop.json < 2 kB.
MAX_JSON_BYTES = 1 << 20

_MAX_INT_DIGITS = 30


def short(value: Any, limit: int = 60) -> str:
    """``repr`` of a value, cut to ``limit`` characters (with a count of what was left out);
    NumPy scalars show as the plain number (1.998, not ``np.float64(1.998)``)."""
    if type(value).__module__ == "numpy" and hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[: limit - 1]}… ({len(text)} characters)"


class _Refuse(ValueError):
    pass


def _pairs(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _Refuse(f"duplicate key {short(k)} (JSON keeps only the last; give each key once)")
        out[k] = v
    return out


def _int(text: str) -> int:
    if len(text.lstrip("-")) > _MAX_INT_DIGITS:
        raise _Refuse(f"an integer of {len(text)} digits (numbers here are physical values: write it as a float)")
    return int(text)


def _constant(name: str) -> Any:
    raise _Refuse(f"{name} is not a JSON number (give a finite value)")


def parse_json_object(text: str, source: str, error: type[Exception] = ValueError) -> dict[str, Any]:
    """Parse JSON text that must be one object; ``error(message)`` on anything else."""
    if text.startswith("\ufeff"):
        text = text[1:]
    try:
        data = json.loads(text, object_pairs_hook=_pairs, parse_int=_int, parse_constant=_constant)
    except _Refuse as exc:
        raise error(f"{source}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise error(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise error(f"{source}: JSON nested too deeply") from None
    if not isinstance(data, dict):
        raise error(f"{source}: expected a JSON object {{...}}, got a JSON {type(data).__name__}")
    return data


def read_json_object(path: str | os.PathLike[str], error: type[Exception] = ValueError,
                     what: str = "JSON file") -> dict[str, Any]:
    """Read ``path`` as UTF-8 JSON holding one object; ``error(message)`` naming the file otherwise."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as fh:
            raw = fh.read(MAX_JSON_BYTES + 1)
    except FileNotFoundError:
        raise error(f"{name}: cannot read the {what}: no such file") from None
    except IsADirectoryError:
        raise error(f"{name}: cannot read the {what}: it is a directory") from None
    except PermissionError:
        raise error(f"{name}: cannot read the {what}: permission denied") from None
    except OSError as exc:
        raise error(f"{name}: cannot read the {what} ({exc.strerror or exc})") from None
    if len(raw) > MAX_JSON_BYTES:
        raise error(f"{name}: larger than {MAX_JSON_BYTES // 1024} KiB; a {what} is a few hundred bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{name}: not UTF-8 text (byte 0x{raw[exc.start]:02X} at offset {exc.start}); "
                    f"save the {what} as UTF-8") from None
    return parse_json_object(text, name, error)
