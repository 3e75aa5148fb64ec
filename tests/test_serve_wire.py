"""The json-numpy fast paths: the sliced-out base64 decodes exactly what the full JSON parse does, every other
layout falls back to it, and response bodies carry the numbers `json.dumps(a.tolist())` carries."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from xvla_jax.serving import json_numpy as _jn

IMG = np.random.default_rng(0).integers(0, 256, (6, 5, 3), dtype=np.uint8)
B64 = base64.b64encode(IMG.tobytes()).decode()


def general(value: str) -> np.ndarray:
    """The general path: the whole string parsed as JSON."""
    return _jn._from_object(json.loads(value), "f")


@pytest.mark.parametrize(
    "value",
    [
        json.dumps({"__numpy__": B64, "dtype": "|u1", "shape": [6, 5, 3]}),  # json(_numpy).dumps: the fast path
        json.dumps({"__numpy__": B64, "dtype": "|u1", "shape": [6, 5, 3]}, separators=(",", ":")),
        json.dumps({"dtype": "|u1", "shape": [6, 5, 3], "__numpy__": B64}),  # another key order
        json.dumps({"__numpy__": B64, "dtype": "|u1", "shape": [6, 5, 3]}).replace("/", "\\/"),  # escaped slashes
        '{"__numpy__": "AAAA", "dtype": "|u1", "shape": [6, 5, 3], "__numpy__": "' + B64 + '"}',  # last one wins
    ],
)
def test_every_layout_decodes_like_the_full_parse(value):
    np.testing.assert_array_equal(_jn.decode(value, "image0"), IMG)
    np.testing.assert_array_equal(general(value), IMG)
    fast = _jn._split_string(value)
    assert fast is None or fast == json.loads(value)  # the fast path only answers what the parser would


@pytest.mark.parametrize(
    "value, message",
    [
        ('{"__numpy__": "' + B64 + '", "dtype": "|u1", "shape": [6, 5, 3]} trailing', "invalid JSON"),
        ('{"__numpy__": "' + B64 + '"}', "missing ['dtype', 'shape']"),
        ('{"__numpy__": "' + B64[:-4] + '!!!!", "dtype": "|u1", "shape": [6, 5, 3]}', "not valid base64"),
        ('{"__numpy__": "' + B64 + '", "dtype": "|u1", "shape": [6, 5, 4]}', "do not fit shape"),
        ('{"__numpy__": "' + B64, "invalid JSON"),  # unterminated
    ],
)
def test_malformed_strings_are_refused_with_the_field_name(value, message):
    with pytest.raises(_jn.WireFormatError, match=r"^image0: .*" + message.replace("[", r"\[").replace("]", r"\]")):
        _jn.decode(value, "image0")


def test_response_body_numbers_match_tolist():
    a = np.random.default_rng(1).normal(size=(30, 20)).astype(np.float32)[:, :7]  # a non-contiguous slice
    chunk = np.ascontiguousarray(a, dtype=np.float64)  # what the server sends
    got = json.loads(_jn.dumps_body({"action": chunk}))
    assert got == json.loads(json.dumps({"action": a.tolist()}))  # the original server's numbers, exactly
    assert np.asarray(got["action"], np.float32).tobytes() == a.tobytes()


def test_stdlib_fallbacks_decode_and_encode_like_pybase64_and_orjson(monkeypatch):
    """The standard-library fallbacks of pybase64 and orjson give the same results."""
    value = json.dumps({"__numpy__": B64, "dtype": "|u1", "shape": [6, 5, 3]})
    a = np.random.default_rng(2).normal(size=(4, 3))
    fast_body = _jn.dumps_body({"action": a})
    monkeypatch.setattr(_jn, "_b64", base64)
    monkeypatch.setattr(_jn, "_orjson", None)
    np.testing.assert_array_equal(_jn.decode(value, "image0"), IMG)
    with pytest.raises(_jn.WireFormatError, match="not valid base64"):
        _jn.decode(value.replace(B64[:4], "%%%%"), "image0")
    assert json.loads(_jn.dumps_body({"action": a})) == json.loads(fast_body) == {"action": a.tolist()}
