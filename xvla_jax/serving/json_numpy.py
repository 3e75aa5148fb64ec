"""The json-numpy wire format (compatible with the `json_numpy` package, v2), with strict decoding.

An array travels as `{"__numpy__": <base64 of the C-order bytes>, "dtype": <numpy descr, e.g. "<f8", "|u1">,
"shape": [..]}`; a numpy scalar has `"shape": []`. Original X-VLA clients send each array field as a *string*
holding that JSON object (`json_numpy.dumps(arr)`), inside an otherwise plain JSON request.

`decode` is the server side: it accepts that string, the object itself (clients that `json_numpy.patch()` the
json module) or a nested list, and raises `WireFormatError` with the field name on anything malformed
(bad base64, unsupported dtype, byte count not matching shape, too many bytes) instead of a numpy traceback.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

import numpy as np
from numpy.lib import format as _npformat

KEY = "__numpy__"
# Plain numeric/bool dtypes only: object or structured dtypes from a request are refused.
_KINDS = "biuf"


class WireFormatError(ValueError):
    """A field could not be decoded as an array."""


def encode(a: np.ndarray | np.generic) -> dict[str, Any]:
    """Array → the json-numpy object (same bytes and keys as `json_numpy.default`)."""
    a = np.asarray(a) if not isinstance(a, np.generic) else a
    data = a.tobytes() if isinstance(a, np.generic) else np.ascontiguousarray(a).tobytes()
    return {KEY: base64.b64encode(data).decode(), "dtype": _npformat.dtype_to_descr(a.dtype), "shape": list(a.shape)}


def _default(o: Any) -> Any:
    if isinstance(o, (np.ndarray, np.generic)):
        return encode(o)
    raise TypeError(f"Object of type {o.__class__.__name__} is not JSON serializable")


def dumps(obj: Any, **kw) -> str:
    """`json.dumps` with arrays (anywhere in `obj`) in json-numpy form; `dumps(arr)` is what X-VLA clients send."""
    return json.dumps(obj, default=_default, **kw)


def _hook(d: dict) -> Any:
    return _from_object(d, "value") if KEY in d else d


def loads(s: str | bytes) -> Any:
    """`json.loads` turning json-numpy objects back into arrays (strictly; see `decode`)."""
    return json.loads(s, object_hook=_hook)


def _from_object(d: dict, field: str, max_bytes: int | None = None) -> np.ndarray:
    missing = [k for k in (KEY, "dtype", "shape") if k not in d]
    if missing:
        raise WireFormatError(
            f"{field}: json-numpy object is missing {missing}; expected keys ['{KEY}', 'dtype', 'shape']"
        )
    descr, shape, data = d["dtype"], d["shape"], d[KEY]
    if not isinstance(descr, str):
        raise WireFormatError(f"{field}: dtype must be a simple numpy descr string like '<f4', got {descr!r}")
    try:
        dtype = _npformat.descr_to_dtype(descr)
    except (TypeError, ValueError) as e:
        raise WireFormatError(f"{field}: unknown dtype {descr!r} ({e})") from None
    if dtype.kind not in _KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireFormatError(f"{field}: dtype {descr!r} is not supported; send bool, integer or float arrays")
    if not isinstance(shape, (list, tuple)) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise WireFormatError(f"{field}: shape must be a list of non-negative ints, got {shape!r}")
    if not isinstance(data, str):
        raise WireFormatError(f"{field}: '{KEY}' must be a base64 string, got {type(data).__name__}")
    n = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if max_bytes is not None and n > max_bytes:
        raise WireFormatError(
            f"{field}: array of shape {list(shape)} {dtype} is {n} bytes, over the limit of {max_bytes} bytes"
        )
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as e:
        raise WireFormatError(f"{field}: '{KEY}' is not valid base64 ({e})") from None
    if len(raw) != n:
        raise WireFormatError(
            f"{field}: {len(raw)} data bytes do not fit shape {list(shape)} of dtype {descr} ({n} bytes expected)"
        )
    a = np.frombuffer(raw, dtype=dtype)
    return a.reshape(shape) if shape else a.reshape(())


def decode(value: Any, field: str, *, max_bytes: int | None = None) -> np.ndarray:
    """A request field → array: a json-numpy string, a json-numpy object, or a (nested) list of numbers."""
    if isinstance(value, (str, bytes)):
        try:
            value = json.loads(value)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise WireFormatError(f"{field}: not a json-numpy string (invalid JSON: {e})") from None
    if isinstance(value, dict):
        return _from_object(value, field, max_bytes)
    if isinstance(value, (list, tuple, int, float)) and not isinstance(value, bool):
        try:
            a = np.asarray(value)
        except (ValueError, TypeError) as e:
            raise WireFormatError(f"{field}: list is not a rectangular array of numbers ({e})") from None
        if a.dtype.kind not in _KINDS:
            raise WireFormatError(f"{field}: list is not a rectangular array of numbers (got dtype {a.dtype})")
        if max_bytes is not None and a.nbytes > max_bytes:
            raise WireFormatError(f"{field}: array is {a.nbytes} bytes, over the limit of {max_bytes} bytes")
        return a
    raise WireFormatError(
        f"{field}: expected a json-numpy string/object or a list of numbers, got {type(value).__name__}"
    )
