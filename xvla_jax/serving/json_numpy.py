"""The json-numpy wire format (compatible with the `json_numpy` package, v2), with strict decoding.

An array travels as `{"__numpy__": <base64 of the C-order bytes>, "dtype": <numpy descr, e.g. "<f8", "|u1">,
"shape": [..]}`; a numpy scalar has `"shape": []`. Original X-VLA clients send each array field as a *string*
holding that JSON object (`json_numpy.dumps(arr)`), inside an otherwise plain JSON request.

`decode` is the server side: it accepts that string, the object itself (clients that `json_numpy.patch()` the
json module) or a nested list, and raises `WireFormatError` with the field name on anything malformed
(bad base64, unsupported dtype, byte count not matching shape, too many bytes) instead of a numpy traceback.

Speed (the server decodes two 256x256 images per request; `benchmarks/serve_latency.py`): a string in the exact
layout `json.dumps` / `json_numpy.dumps` write (`{"__numpy__": "<base64>", ...}`) is not parsed as JSON a second
time: the base64 is sliced out (it cannot hold a quote or a backslash) and only the short rest is parsed; any
other layout takes the general path. With the `serve` extra (`pip install -e ".[serve]"`) `pybase64` (SIMD)
decodes the base64 and `orjson` writes response bodies (`dumps_body`); without them the standard library does
the same, slower. Request bodies stay with `json.loads`: it refuses deep nesting with a RecursionError, while
orjson 3.8 crashes the process on ~200k nested brackets.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

import numpy as np
from numpy.lib import format as _npformat

try:  # optional (the `serve` extra): ~40x faster base64 of large arrays, same strictness
    import pybase64 as _b64
except ImportError:  # pragma: no cover - exercised where the extra is absent
    _b64 = base64
try:  # optional (the `serve` extra): response bodies (we write them; requests are parsed by `json`)
    import orjson as _orjson
except ImportError:  # pragma: no cover
    _orjson = None

KEY = "__numpy__"
# Plain numeric/bool dtypes only: object or structured dtypes from a request are refused.
_KINDS = "biuf"
# How json.dumps (default separators) starts a json-numpy string: the fast path's prefix.
_PREFIX = '{"' + KEY + '": "'


class WireFormatError(ValueError):
    """A field could not be decoded as an array."""


class ArrayTooLarge(WireFormatError):
    """A field's array is over the byte limit (the server answers 413, not 400)."""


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


def dumps_body(obj: Any) -> bytes:
    """A response (lists of floats, strings, ints) → JSON bytes; orjson writes the same numbers (shortest
    round-trip repr of each float64) ~15x faster than `json.dumps` for an action chunk."""
    if _orjson is not None:
        return _orjson.dumps(obj, option=_orjson.OPT_SERIALIZE_NUMPY)
    return json.dumps(obj, separators=(",", ":"), default=_tolist).encode()


def _tolist(o: Any) -> Any:
    if isinstance(o, (np.ndarray, np.generic)):
        return o.tolist()
    raise TypeError(f"Object of type {o.__class__.__name__} is not JSON serializable")


def _split_string(value: str) -> dict | None:
    """A json-numpy string in `json.dumps` layout → its object without parsing the base64 as JSON; None when the
    layout differs (escapes, other key order, other separators): the caller then parses the whole string."""
    if not value.startswith(_PREFIX):
        return None
    end = value.find('"', len(_PREFIX))
    if end < 0 or value[end + 1 : end + 2] != ",":
        return None
    data = value[len(_PREFIX) : end]
    if "\\" in data:  # a JSON escape inside the base64: let the JSON parser resolve it
        return None
    try:
        rest = json.loads("{" + value[end + 2 :])
    except (json.JSONDecodeError, RecursionError):
        return None
    if not isinstance(rest, dict) or KEY in rest:  # a duplicate key: JSON's last-one-wins needs the full parse
        return None
    rest[KEY] = data
    return rest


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
        raise ArrayTooLarge(
            f"{field}: array of shape {list(shape)} {dtype} is {n} bytes, over the limit of {max_bytes} bytes"
        )
    try:
        raw = _b64.b64decode(data, validate=True)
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
        fast = _split_string(value) if isinstance(value, str) else None
        if fast is not None:
            return _from_object(fast, field, max_bytes)
        try:
            value = json.loads(value)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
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
            raise ArrayTooLarge(f"{field}: array is {a.nbytes} bytes, over the limit of {max_bytes} bytes")
        return a
    raise WireFormatError(
        f"{field}: expected a json-numpy string/object or a list of numbers, got {type(value).__name__}"
    )
