"""Chunk execution on the robot side: action chunks → commands at the control rate (numpy only, no jax).

The model's 30 actions are anchors over the domain's horizon, not control ticks: the training data resamples
each trajectory at `linspace(t_obs, t_obs + qdur, 31)` and the chunk is points 1..30 (`data/resample.py`), so
anchor k (0-based) is the pose to be at `t_obs + (k + 1) * qdur / 30`. This module time-stamps the anchors,
interpolates between them (linear for xyz and gripper, geodesic for rotation: Rotate6D → rotation matrix →
quaternion slerp → Rotate6D), thresholds the gripper, and combines consecutive chunks:

    mode         command at query time q = now + 1 / control_hz (the setpoint the controller reaches next tick)
    none         the next anchor (the original clients: one anchor per tick when control rate = anchor rate)
    interpolate  the newest chunk, interpolated at q
    ensemble     ACT temporal ensembling: every stored chunk covering q, weights exp(-m * i), i = 0 the oldest
    blend        the newest chunk, cross-faded with the previous one over `blend_s` after each switch

    ex = ChunkExecutor(ExecutorConfig(mode="blend", control_hz=20, qdur=1.0, horizon_s=0.5))
    for tick in range(n):
        now = tick / 20
        if ex.needs_chunk(now):
            ex.add_chunk(policy(obs), t_obs=now)     # actions [30, 20]; valid_from=arrival drops past anchors
        env.step(ex.command(now))                   # [20], gripper thresholded

`AsyncInference` requests the next chunk in a background thread while the current one executes, measures the
round trip, asks early by that much, and starts each new chunk at its arrival (latency compensation). Rotation
averaging in `ensemble` is the chordal mean of the Rotate6D numbers (consumers re-orthonormalize with
Gram-Schmidt, as the model's own outputs need); it equals the geodesic mean for nearby rotations.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, Self

import numpy as np

from xvla_jax.actions import rot6d as _rot6d

MODES = ("none", "interpolate", "ensemble", "blend")
_TOL = 1e-9  # seconds: anchor times computed from sums of floats compare within this


@dataclasses.dataclass(frozen=True)
class ActionLayout:
    """Where the rotations and grippers sit in an action vector; everything else interpolates linearly."""

    rot: tuple[tuple[int, int], ...] = ((3, 9), (13, 19))  # Rotate6D blocks [start, stop)
    grip: tuple[int, ...] = (9, 19)
    rot6d_layout: str = "row"  # "row" (X-VLA datasets) or "col" (LIBERO); geodesics are layout-aware

    @classmethod
    def ee6d(cls, rot6d_layout: str = "row") -> ActionLayout:
        """The aligned 20-d layout: per arm [xyz, rot6d, gripper]."""
        return cls(rot6d_layout=rot6d_layout)

    @classmethod
    def linear(cls, grip: Sequence[int] = ()) -> ActionLayout:
        """Joint or `auto` actions: no rotation blocks."""
        return cls(rot=(), grip=tuple(grip))

    def check(self, dim: int) -> None:
        bad = [b for b in self.rot if not 0 <= b[0] < b[1] <= dim or b[1] - b[0] != 6]
        bad += [g for g in self.grip if not 0 <= g < dim]
        if bad:
            raise ValueError(f"ActionLayout {self}: entries {bad} do not fit actions of dim {dim}")


def _slerp_matrices(r0: np.ndarray, r1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Geodesic between rotation matrices [..., 3, 3] at fractions s [...] (quaternion slerp, shortest arc)."""
    q0, q1 = _rot6d.matrix_to_quat(r0), _rot6d.matrix_to_quat(r1)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    s = s[..., None]
    near = sin < 1e-6  # (almost) the same rotation: lerp is exact enough and avoids 0/0
    w0 = np.where(near, 1 - s, np.sin((1 - s) * theta) / np.where(near, 1.0, sin))
    w1 = np.where(near, s, np.sin(s * theta) / np.where(near, 1.0, sin))
    return _rot6d.quat_to_matrix(w0 * q0 + w1 * q1)


def _valid_rot6d(v: np.ndarray, layout: str) -> np.ndarray:
    """[..., 6] → [...] bool: both halves non-zero and not parallel (a zero right arm is not a rotation)."""
    a1, a2 = (v[..., 0::2], v[..., 1::2]) if layout == "row" else (v[..., :3], v[..., 3:])
    n1, n2 = np.linalg.norm(a1, axis=-1), np.linalg.norm(a2, axis=-1)
    return (n1 > 1e-6) & (n2 > 1e-6) & (np.linalg.norm(np.cross(a1, a2), axis=-1) > 1e-6 * n1 * n2)


def _halves(x: np.ndarray, layout: str) -> np.ndarray:
    """Rotate6D [..., 6] → its two 3-vectors as columns [..., 3, 2]."""
    return x.reshape(x.shape[:-1] + (3, 2)) if layout == "row" else np.stack([x[..., :3], x[..., 3:]], axis=-1)


def _from_halves(a: np.ndarray, layout: str) -> np.ndarray:
    return a.reshape(a.shape[:-2] + (6,)) if layout == "row" else np.concatenate([a[..., 0], a[..., 1]], axis=-1)


def blend_poses(v0: np.ndarray, v1: np.ndarray, s: np.ndarray | float, layout: ActionLayout) -> np.ndarray:
    """`(1 - s) v0 + s v1` per row, geodesic in the rotation blocks; exactly v0 at s = 0 and v1 at s = 1.

    v0, v1: [..., a]; s: [...] or a scalar. A Rotate6D block is `R[:, :2] @ U` with R its Gram-Schmidt rotation
    and U upper-triangular (what Gram-Schmidt divides out: identity for orthonormal anchors). R follows the
    geodesic and U is blended linearly, so non-orthonormal model outputs are reproduced at the anchors and the
    rotation read back from any blend (by Gram-Schmidt, as consumers do) is exactly the geodesic one.
    """
    v0, v1 = np.asarray(v0, np.float64), np.asarray(v1, np.float64)
    s = np.broadcast_to(np.asarray(s, np.float64), v0.shape[:-1])
    out = (1 - s)[..., None] * v0 + s[..., None] * v1
    lay = layout.rot6d_layout
    for a, b in layout.rot:
        x0, x1 = v0[..., a:b], v1[..., a:b]
        r0, r1 = _rot6d.rot6d_to_matrix(x0, lay), _rot6d.rot6d_to_matrix(x1, lay)
        u0 = np.swapaxes(r0[..., :, :2], -1, -2) @ _halves(x0, lay)  # [..., 2, 2]
        u1 = np.swapaxes(r1[..., :, :2], -1, -2) @ _halves(x1, lay)
        u = (1 - s)[..., None, None] * u0 + s[..., None, None] * u1
        geo = _from_halves(_slerp_matrices(r0, r1, s)[..., :, :2] @ u, lay)
        ok = _valid_rot6d(x0, lay) & _valid_rot6d(x1, lay)
        out[..., a:b] = np.where(ok[..., None], geo, out[..., a:b])
    return out


def interpolate(times: np.ndarray, values: np.ndarray, query: np.ndarray, layout: ActionLayout) -> np.ndarray:
    """Piecewise geodesic interpolation of anchors `values [n, a]` at `times [n]` (increasing) → `[m, a]`.

    Queries before the first or after the last anchor are clamped to it.
    """
    times, values = np.asarray(times, np.float64), np.asarray(values, np.float64)
    query = np.atleast_1d(np.asarray(query, np.float64))
    if values.ndim != 2 or times.shape != values.shape[:1]:
        raise ValueError(f"interpolate: expected times [n] and values [n, a], got {times.shape} and {values.shape}")
    if len(times) == 1:
        return np.repeat(values, len(query), axis=0)
    i = np.clip(np.searchsorted(times, query, side="right") - 1, 0, len(times) - 2)
    s = np.clip((query - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)
    return blend_poses(values[i], values[i + 1], s, layout)


@dataclasses.dataclass(frozen=True)
class Chunk:
    """One predicted chunk with its clock: anchor k is due at `t_obs + (k + 1) * dt`."""

    actions: np.ndarray  # [t, a] anchors in the domain's layout
    t_obs: float  # when the observation was taken (seconds, the executor's clock)
    dt: float  # anchor spacing: qdur / t
    start: np.ndarray | None = None  # [a] the state at t_obs (proprio), the segment before the first anchor
    valid_from: float | None = None  # arrival time; anchors due at or before it are past (latency compensation)

    @property
    def times(self) -> np.ndarray:
        return self.t_obs + self.dt * np.arange(1, len(self.actions) + 1)

    @property
    def end(self) -> float:
        return self.t_obs + self.dt * len(self.actions)

    @property
    def begin(self) -> float:
        """First time this chunk may command: its arrival (or observation) time."""
        return self.t_obs if self.valid_from is None else max(self.t_obs, self.valid_from)

    def remaining(self) -> np.ndarray:
        """Indices of the anchors still ahead at arrival (all of them without `valid_from`)."""
        return np.flatnonzero(self.times > self.begin + _TOL)

    def covers(self, q: float) -> bool:
        first = self.t_obs if self.start is not None else self.times[0]
        return max(first, self.begin) - _TOL <= q <= self.end + _TOL

    def at(self, q: np.ndarray | float, layout: ActionLayout) -> np.ndarray:
        """Interpolated anchors at times q (clamped to the chunk); `start` anchors the segment before anchor 0."""
        times, values = self.times, self.actions
        if self.start is not None:
            times = np.concatenate([[self.t_obs], times])
            values = np.concatenate([np.asarray(self.start, np.float64)[None], values], axis=0)
        return interpolate(times, values, q, layout)

    def next_anchor(self, q: float) -> np.ndarray:
        """The first anchor due at or after q (clamped to the last one): zero-order execution."""
        k = int(np.ceil((q - self.t_obs) / self.dt - 1e-6)) - 1
        return np.asarray(self.actions[min(max(k, 0), len(self.actions) - 1)], np.float64)


@dataclasses.dataclass(frozen=True)
class ExecutorConfig:
    """How chunks become commands; see the module docstring for the modes."""

    mode: str = "interpolate"
    control_hz: float = 30.0  # robot command rate
    qdur: float = 1.0  # seconds one chunk covers (the domain's horizon in training, e.g. LIBERO 1.0)
    horizon_s: float | None = None  # execution horizon: ask for the next chunk this long after an observation
    ensemble_decay: float = 0.01  # ACT's m, per chunk: weights exp(-m * i), i = 0 the oldest (m < 0: newest first)
    blend_s: float = 0.2  # blend: cross-fade length after a switch
    gripper_threshold: float | None = 0.5  # None: pass the (interpolated) gripper probability through
    gripper_values: tuple[float, float] = (0.0, 1.0)  # (open, closed) commands; LIBERO's controller takes (-1, 1)
    layout: ActionLayout = ActionLayout()

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"ExecutorConfig.mode={self.mode!r}; expected one of {MODES}")
        if self.control_hz <= 0 or self.qdur <= 0:
            raise ValueError(f"ExecutorConfig: control_hz ({self.control_hz}) and qdur ({self.qdur}) must be > 0")
        if self.horizon_s is not None and not 0 < self.horizon_s <= self.qdur + _TOL:
            raise ValueError(f"ExecutorConfig.horizon_s={self.horizon_s} must be in (0, qdur={self.qdur}]")
        if self.mode == "blend" and self.blend_s <= 0:
            raise ValueError(f"ExecutorConfig.blend_s={self.blend_s} must be > 0 in blend mode")


class ChunkExecutor:
    """Turns chunks into per-tick commands on a caller-supplied clock (seconds); not thread-safe."""

    def __init__(self, config: ExecutorConfig = ExecutorConfig()):
        self.config = config
        self.chunks: list[Chunk] = []  # oldest first; expired ones are dropped
        self._switch: float | None = None  # blend: when the newest chunk took over

    @property
    def tick(self) -> float:
        return 1.0 / self.config.control_hz

    def reset(self) -> None:
        self.chunks.clear()
        self._switch = None

    def add_chunk(
        self, actions: np.ndarray, t_obs: float, *, valid_from: float | None = None, start: np.ndarray | None = None
    ) -> Chunk:
        """Add a chunk observed at `t_obs` that arrived at `valid_from` (anchors due by then are dropped)."""
        a = np.asarray(actions, np.float64)
        if a.ndim != 2 or len(a) == 0:
            raise ValueError(f"ChunkExecutor.add_chunk: expected actions [t, a], got shape {list(a.shape)}")
        self.config.layout.check(a.shape[1])
        if start is not None and np.shape(start) != a.shape[1:]:
            raise ValueError(
                f"ChunkExecutor.add_chunk: start has shape {list(np.shape(start))}, expected "
                f"[{a.shape[1]}] like one action"
            )
        if self.chunks and a.shape[1] != self.chunks[-1].actions.shape[1]:
            raise ValueError(
                f"ChunkExecutor.add_chunk: action dim {a.shape[1]} differs from the previous chunk's "
                f"{self.chunks[-1].actions.shape[1]}"
            )
        chunk = Chunk(a, float(t_obs), self.config.qdur / len(a), start, valid_from)
        self._switch = chunk.begin
        self.chunks = [c for c in self.chunks if c.end > chunk.begin + _TOL] + [chunk]
        if self.config.mode in ("none", "interpolate"):
            self.chunks = self.chunks[-1:]
        elif self.config.mode == "blend":
            self.chunks = self.chunks[-2:]
        return chunk

    def needs_chunk(self, now: float, latency: float = 0.0) -> bool:
        """Whether to ask for the next chunk now, given a round trip of `latency` seconds."""
        if not self.chunks:
            return True
        horizon = self.config.qdur if self.config.horizon_s is None else self.config.horizon_s
        return now + latency >= self.chunks[-1].t_obs + horizon - _TOL

    def command(self, now: float) -> np.ndarray:
        """The command to send at `now`: the setpoint for `now + 1 / control_hz`, gripper thresholded."""
        if not self.chunks:
            raise RuntimeError("ChunkExecutor.command: no chunk yet; add_chunk(...) first (needs_chunk(now) says when)")
        q = float(now) + self.tick
        cmd = self._raw(q)
        c = self.config
        if c.gripper_threshold is not None:
            for g in c.layout.grip:
                cmd[g] = c.gripper_values[1] if cmd[g] > c.gripper_threshold else c.gripper_values[0]
        return cmd

    def _raw(self, q: float) -> np.ndarray:
        c, layout, new = self.config, self.config.layout, self.chunks[-1]
        if c.mode == "none":
            return new.next_anchor(q)
        if c.mode == "interpolate":
            return new.at(q, layout)[0]
        if c.mode == "blend":
            if len(self.chunks) < 2 or q >= self._switch + c.blend_s:
                return new.at(q, layout)[0]
            s = np.clip((q - self._switch) / c.blend_s, 0.0, 1.0)
            return blend_poses(self.chunks[-2].at(q, layout)[0], new.at(q, layout)[0], s, layout)
        live = [i for i, ch in enumerate(self.chunks) if ch.covers(q)]
        if not live:  # past every chunk's end (the next one is late), or before the newest's first anchor
            return new.at(q, layout)[0]
        w = np.exp(-c.ensemble_decay * np.arange(len(live)))
        vals = np.stack([self.chunks[i].at(q, layout)[0] for i in live])
        return (w[:, None] * vals).sum(0) / w.sum()


class AsyncInference:
    """Overlaps inference with execution: the next chunk is requested in a thread while the current one runs.

    `request(observation) -> actions [t, a]` is any blocking call (an HTTP client, `Policy.predict`). Each `step`
    collects a finished request (its chunk starts at its arrival; the anchors due by then are dropped), asks for
    the next chunk when the executor's horizon minus the measured round trip is reached, and returns the command
    for `now`, or None before the first chunk arrives (unless `block_first`).
    """

    def __init__(
        self,
        executor: ChunkExecutor,
        request: Callable[[Any], np.ndarray],
        *,
        clock: Callable[[], float] = time.monotonic,
        rtt_init: float = 0.0,
        rtt_smoothing: float = 0.5,
        block_first: bool = True,
    ):
        self.executor, self.request, self.clock = executor, request, clock
        self.rtt = float(rtt_init)  # smoothed round trip (s)
        self.rtts: list[float] = []  # every measured round trip
        self.dropped: list[int] = []  # anchors dropped by latency compensation, per chunk
        self._smoothing, self._block_first = rtt_smoothing, block_first
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="xvla-async-infer")
        self._future: concurrent.futures.Future | None = None
        self._lock = threading.Lock()

    def _call(self, obs: Any, t_obs: float) -> tuple[np.ndarray, float, float]:
        actions = np.asarray(self.request(obs))
        return actions, t_obs, self.clock()

    def _collect(self, wait: bool) -> None:
        fut = self._future
        if fut is None or not (wait or fut.done()):
            return
        self._future = None
        actions, t_obs, t_done = fut.result()  # re-raises the request's exception here, in the control loop
        rtt = t_done - t_obs
        self.rtts.append(rtt)
        self.rtt = rtt if len(self.rtts) == 1 else self._smoothing * rtt + (1 - self._smoothing) * self.rtt
        chunk = self.executor.add_chunk(actions, t_obs, valid_from=max(t_done, self.clock()))
        self.dropped.append(len(chunk.actions) - len(chunk.remaining()))

    def step(self, observe: Callable[[], Any]) -> np.ndarray | None:
        """One control tick: `observe()` is called only when a new chunk is requested."""
        with self._lock:
            self._collect(wait=False)
            now = self.clock()
            if self._future is None and self.executor.needs_chunk(now, self.rtt):
                obs = observe()
                self._future = self._pool.submit(self._call, obs, self.clock())
            if not self.executor.chunks:
                if not self._block_first or self._future is None:
                    return None
                self._collect(wait=True)
                now = self.clock()
            return self.executor.command(now)

    def wait(self) -> None:
        """Block until the in-flight request (if any) is collected."""
        with self._lock:
            self._collect(wait=True)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
