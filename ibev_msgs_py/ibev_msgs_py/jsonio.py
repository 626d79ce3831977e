"""Strict JSON for the project's reports (pure): one ``json_safe`` and one atomic writer.

Reports hold NaN for quantities that are not available; RFC 8259 has no NaN, so they are
written as ``null``. Every report file is replaced atomically (temporary file in the same
directory + ``os.replace``), so a reader never sees half a report and a crash mid-write
leaves the previous one.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Union

import numpy as np


#: Leaves that are JSON as they are (exact types: a subclass takes the long way); also
#: ``provenance.canonical_json``'s.
PLAIN_LEAF_TYPES = frozenset((str, int, bool, type(None)))


def json_safe(value: Any) -> Any:
    """NaN/inf -> None, numpy -> Python, tuples -> lists, dict keys -> str (strict JSON)."""
    kind = type(value)
    if kind is float:  # the common leaves first: a sweep converts ~800 per run
        return value if math.isfinite(value) else None
    if kind in PLAIN_LEAF_TYPES:
        return value
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, complex):
        return [value.real, value.imag]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    return value


def dumps(obj: Any, indent: Union[int, None] = 1) -> str:
    """``obj`` as strict JSON (key order kept)."""
    return json.dumps(json_safe(obj), indent=indent, allow_nan=False)


def write_json_atomic(path: Union[str, Path], obj: Any, indent: Union[int, None] = 1) -> None:
    """Write ``obj`` as strict JSON (plus a newline) to ``path``, replacing it atomically."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(dumps(obj, indent) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
