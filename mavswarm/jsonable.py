"""JSON-ready values: the reports' ``to_dict`` documents hold plain Python, never numpy scalars.

The math returns numpy scalars where it computes with numpy (``np.float64`` margins, and an
``np.bool_`` from comparing one); :func:`json_ready` turns a whole document into ``dict`` / ``list`` /
``str`` / ``int`` / ``float`` / ``bool`` / ``None``, so ``json.dumps`` needs no ``default`` and
``isinstance(x, bool)`` holds for every flag. :func:`json_default` is the same conversion as
``json.dumps``'s ``default=``, for a document that did not go through :func:`json_ready`.
Non-finite floats are left as they are (Python's ``json`` writes them as ``Infinity`` / ``NaN``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["json_ready", "json_default"]


def json_ready(o: Any) -> Any:
    """``o`` with every numpy scalar and array, tuple, ``Path`` and complex number made plain JSON values.

    Dicts and lists are copied (keys too: a numpy key becomes its Python value); a complex number
    becomes ``[real, imag]``; anything else unknown is returned as it is (``json.dumps`` then says so).
    """
    if isinstance(o, dict):
        return {_key(k): json_ready(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_ready(v) for v in o]
    if o is None or type(o) in (str, bool, int, float):  # exactly: np.float64 is a float, np.str_ a str
        return o
    try:
        return json_default(o)
    except TypeError:
        return o


def _key(k: Any) -> Any:
    return k.item() if isinstance(k, np.generic) else k


def json_default(o: Any) -> Any:
    """For ``json.dumps(..., default=json_default)``: the plain value of ``o`` (TypeError if it has none)."""
    if isinstance(o, np.ndarray):
        return json_ready(o.tolist())
    if isinstance(o, np.generic):  # np.bool_, np.float64, np.int64, np.str_, np.complex128, ...
        return json_ready(o.item())
    if isinstance(o, complex):
        return [o.real, o.imag]
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"Object of type {type(o).__module__}.{type(o).__qualname__} is not JSON serializable")
