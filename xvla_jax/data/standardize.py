"""Standardizations: a dataset's raw pose/action field -> the aligned trajectory (ee6d 20-d, or auto padded).

Each entry maps `x [..., raw_dim]` to `[..., 20]` float32 and is pure numpy, so serving applies the same
function to the robot's current state to build `proprio`. Select one per domain with `DomainSpec.standardize`
and pass options through `DomainSpec.standardize_kwargs`:

  layout            "row" (default, X-VLA datasets) or "col" (LIBERO) Rotate6D layout of the output
  gripper_threshold raw value threshold for binarization (default 0.5); None keeps the raw value (Droid)
  gripper_closed_above  True: closed (1) when raw > threshold; False: closed when raw < threshold
  gripper_invert    apply `1 - g` first (Bridge/RoboTwin, 1 = open)
  scalar_first      quaternions as (w, x, y, z) instead of (x, y, z, w)
  seq               Euler sequence, scipy convention (default "xyz" extrinsic)

Raw layouts (per arm, arms concatenated left then right):
  ee_quat  [xyz, quat(4), grip] = 8    ee_euler [xyz, euler(3), grip] = 7    ee_rotmat [xyz, R row-major(9), grip] = 13
  bimanual_{quat,euler,rotmat}: two of those;  ee6d: already aligned 20-d;  auto: any width <= 20, zero-padded
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from xvla_jax.actions import ee6d as _ee6d
from xvla_jax.actions import rot6d as _rot6d

_COMMON = {"layout", "gripper_threshold", "gripper_closed_above", "gripper_invert"}


@dataclasses.dataclass(frozen=True)
class Standardization:
    fn: Callable[..., np.ndarray]
    raw_dim: int | None  # None: any width (auto)
    kwargs: frozenset  # accepted option names
    doc: str


REGISTRY: dict[str, Standardization] = {}


def register(name: str, raw_dim: int | None, kwargs=(), doc: str = ""):
    def deco(fn):
        REGISTRY[name] = Standardization(fn, raw_dim, frozenset(kwargs), doc or (fn.__doc__ or "").strip())
        return fn

    return deco


def _gripper(g, gripper_threshold=0.5, gripper_closed_above=True, gripper_invert=False):
    g = np.asarray(g, dtype=np.float64)
    if gripper_invert:
        g = 1.0 - g
    if gripper_threshold is None:
        return g
    return _ee6d.binarize_gripper(g, threshold=gripper_threshold, closed_above=gripper_closed_above)


def _arm(x, rot_fn, rot_dim, grip_kw):
    pos, rot, grip = x[..., :3], x[..., 3 : 3 + rot_dim], x[..., 3 + rot_dim]
    return _ee6d.arm_vector(pos, rot_fn(rot), _gripper(grip, **grip_kw))


def _split_common(kw):
    layout = kw.pop("layout", "row")
    grip_kw = {k: kw.pop(k) for k in ("gripper_threshold", "gripper_closed_above", "gripper_invert") if k in kw}
    return layout, grip_kw


def _quat_fn(layout, scalar_first=False):
    return lambda r: _rot6d.quat_to_rot6d(r, layout, scalar_first=scalar_first)


def _euler_fn(layout, seq="xyz"):
    return lambda r: _rot6d.euler_to_rot6d(r, layout, seq=seq)


def _mat_fn(layout):
    return lambda r: _rot6d.matrix_to_rot6d(r.reshape(r.shape[:-1] + (3, 3)), layout)


_KINDS = {"quat": (4, _quat_fn, {"scalar_first"}), "euler": (3, _euler_fn, {"seq"}), "rotmat": (9, _mat_fn, set())}


def _make(kind: str, arms: int):
    rot_dim, make_rot, extra = _KINDS[kind]
    per_arm = 3 + rot_dim + 1

    def fn(x: np.ndarray, **kw) -> np.ndarray:
        layout, grip_kw = _split_common(dict(kw))
        rot_kw = {k: v for k, v in kw.items() if k in extra}
        rot_fn = make_rot(layout, **rot_kw)
        x = np.asarray(x, dtype=np.float64)
        left = _arm(x[..., :per_arm], rot_fn, rot_dim, grip_kw)
        right = _arm(x[..., per_arm : 2 * per_arm], rot_fn, rot_dim, grip_kw) if arms == 2 else None
        return _ee6d.pack(left, right)

    name = f"ee_{kind}" if arms == 1 else f"bimanual_{kind}"
    doc = f"{'single-arm' if arms == 1 else 'bimanual'} [xyz, {kind}({rot_dim}), grip] x{arms} -> ee6d"
    register(name, per_arm * arms, _COMMON | extra, doc)(fn)


for _kind in _KINDS:
    _make(_kind, 1)
    _make(_kind, 2)


@register("ee6d", 20, {"input_layout", "layout"})
def _passthrough(x: np.ndarray, input_layout: str = "row", layout: str = "row") -> np.ndarray:
    """already aligned 20-d ee6d (optionally reorders the Rotate6D layout)"""
    x = np.array(x, dtype=np.float64)
    if input_layout != layout:
        for sl in (_ee6d.LEFT_ROT, _ee6d.RIGHT_ROT):
            x[..., sl] = _rot6d.convert_layout(x[..., sl], input_layout, layout)
    return x.astype(np.float32)


@register("auto", None, set())
def _auto(x: np.ndarray) -> np.ndarray:
    """arbitrary action space (joints, ...): zero-padded to 20 dims"""
    x = np.asarray(x, dtype=np.float32)
    if x.shape[-1] > _ee6d.DIM:
        raise ValueError(f"auto standardization: raw width {x.shape[-1]} > {_ee6d.DIM}")
    pad = [(0, 0)] * (x.ndim - 1) + [(0, _ee6d.DIM - x.shape[-1])]
    return np.pad(x, pad)


def get(name: str) -> Standardization:
    if name not in REGISTRY:
        raise ValueError(f"unknown standardization {name!r}; registered: {sorted(REGISTRY)}")
    return REGISTRY[name]


def check_kwargs(name: str, kwargs: Mapping[str, Any], where: str = "") -> None:
    st = get(name)
    unknown = sorted(set(kwargs) - st.kwargs)
    if unknown:
        raise ValueError(f"{where}standardize={name!r} does not take {unknown}; it takes {sorted(st.kwargs)}")


def apply(
    name: str, x: np.ndarray, kwargs: Mapping[str, Any] | None = None, *, where: str = "", raw_dim: int | None = None
) -> np.ndarray:
    """Run standardization `name` on `x [..., raw_dim]` with shape checking -> float32 [..., 20]."""
    st = get(name)
    kwargs = dict(kwargs or {})
    check_kwargs(name, kwargs, where)
    want = st.raw_dim if st.raw_dim is not None else raw_dim
    x = np.asarray(x)
    if x.ndim == 0 or (want is not None and x.shape[-1] != want):
        raise _rot6d.LastDimError(
            f"{where}expected last dim {want} for standardize={name!r} ({st.doc}), got shape {x.shape}"
        )
    out = st.fn(x, **kwargs)
    return np.asarray(out, dtype=np.float32)
