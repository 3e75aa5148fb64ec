"""Chunk executor: interpolation, temporal ensembling, overlap blending, latency compensation (synthetic data)."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from xvla_jax.actions import rot6d as _rot6d
from xvla_jax.serving import executor as _ex

LAYOUT = _ex.ActionLayout.ee6d()


def true_pose(t: np.ndarray, layout: str = "row") -> np.ndarray:
    """A smooth single-arm ee6d trajectory [len(t), 20]: a curve in xyz, turning about z and x, gripper closing."""
    t = np.atleast_1d(np.asarray(t, np.float64))
    pos = np.stack([0.3 * np.sin(t), 0.2 * np.cos(t), 0.1 * t], -1)
    rot = _rot6d.euler_to_rot6d(np.stack([0.3 * np.sin(t), np.zeros_like(t), 0.8 * t], -1), layout)
    grip = (t > 1.5).astype(np.float64) * 0.9 + 0.05
    out = np.zeros((len(t), 20))
    out[:, 0:3], out[:, 3:9], out[:, 9] = pos, rot, grip
    return out


def chunk_from(t_obs: float, qdur: float = 1.0, n: int = 30, bias: np.ndarray | None = None) -> np.ndarray:
    """What a model would predict at t_obs: the true anchors, plus a per-chunk offset (chunk-to-chunk disagreement)."""
    a = true_pose(t_obs + qdur / n * np.arange(1, n + 1))
    if bias is not None:
        a[:, :3] += bias
    return a


def angle_between(r0: np.ndarray, r1: np.ndarray) -> np.ndarray:
    c = (np.trace(np.swapaxes(r0, -1, -2) @ r1, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(c, -1, 1))


def test_executor_imports_no_jax():
    code = "import sys, xvla_jax.serving.executor; bad = [m for m in ('jax', 'flax') if m in sys.modules]; print(bad)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("layout", ["row", "col"])
def test_interpolation_hits_anchors_and_is_continuous_and_geodesic(layout):
    lay = _ex.ActionLayout.ee6d(layout)
    times = np.linspace(0.1, 1.0, 10)
    anchors = true_pose(times * 3, layout)  # large rotation steps between anchors
    anchors[:, 3:9] *= np.linspace(0.8, 1.3, 10)[:, None]  # model outputs are not orthonormal: still reproduced
    np.testing.assert_allclose(_ex.interpolate(times, anchors, times, lay), anchors, atol=1e-12)

    dense = np.linspace(0.1, 1.0, 9001)
    v = _ex.interpolate(times, anchors, dense, lay)
    step = np.abs(np.diff(v, axis=0)).max()
    assert step < 1e-3, f"interpolation jumps by {step} between samples 1e-4 s apart"

    mid = _ex.interpolate(times, anchors, (times[:-1] + times[1:]) / 2, lay)
    r = _rot6d.rot6d_to_matrix(anchors[:, 3:9], layout)
    rm = _rot6d.rot6d_to_matrix(mid[:, 3:9], layout)
    np.testing.assert_allclose(angle_between(r[:-1], rm), angle_between(r[:-1], r[1:]) / 2, atol=1e-9)
    np.testing.assert_allclose(angle_between(rm, r[1:]), angle_between(r[:-1], r[1:]) / 2, atol=1e-9)
    np.testing.assert_allclose(mid[:, :3], (anchors[:-1, :3] + anchors[1:, :3]) / 2, atol=1e-12)
    np.testing.assert_allclose(mid[:, 10:], 0.0)  # the absent right arm stays zero (no rotation to slerp)


def test_zero_order_mode_reproduces_one_anchor_per_tick():
    ex = _ex.ChunkExecutor(_ex.ExecutorConfig(mode="none", control_hz=30, qdur=1.0, gripper_threshold=None))
    a = chunk_from(0.0)
    ex.add_chunk(a, t_obs=0.0)
    got = np.stack([ex.command(k / 30) for k in range(30)])
    np.testing.assert_array_equal(got, a)  # the original clients: anchor k at tick k
    assert not ex.needs_chunk(29 / 30) and ex.needs_chunk(30 / 30)


def test_ensembling_identical_chunks_is_the_identity():
    cfg = _ex.ExecutorConfig(
        mode="ensemble", control_hz=50, qdur=1.0, horizon_s=0.1, ensemble_decay=0.3, gripper_threshold=None
    )
    ens = _ex.ChunkExecutor(cfg)
    ref = _ex.ChunkExecutor(
        _ex.ExecutorConfig(mode="interpolate", control_hz=50, qdur=399 / 30, gripper_threshold=None)
    )
    ref.add_chunk(true_pose(np.arange(1, 400) / 30), t_obs=0.0)  # one long chunk on the same 1/30 s grid
    n_live = []
    for k in range(150):
        now = k / 50
        if ens.needs_chunk(now):
            t_obs = np.floor(now * 30 + 1e-9) / 30  # observations on the anchor grid: chunks agree where they overlap
            ens.add_chunk(chunk_from(t_obs), t_obs=t_obs)
        n_live.append(len(ens.chunks))
        np.testing.assert_allclose(ens.command(now), ref.command(now), atol=1e-9)
    assert max(n_live) >= 8  # really averaged several chunks

    same = _ex.ChunkExecutor(cfg)
    for _ in range(3):
        same.add_chunk(chunk_from(0.2), t_obs=0.2)
    one = _ex.ChunkExecutor(cfg)
    one.add_chunk(chunk_from(0.2), t_obs=0.2)
    for now in np.linspace(0.2, 1.2, 37):
        np.testing.assert_allclose(same.command(now), one.command(now), atol=1e-12)


def boundary_jumps(
    mode: str, *, seconds: float = 6.0, hz: float = 50.0, horizon: float = 0.5, seed: int = 0, **kw
) -> tuple[float, float]:
    """Run chunks with per-chunk position errors (sd 1 cm); → (max jump at chunk switches, max jump elsewhere) [m]."""
    rng = np.random.default_rng(seed)
    ex = _ex.ChunkExecutor(_ex.ExecutorConfig(mode=mode, control_hz=hz, qdur=1.0, horizon_s=horizon, **kw))
    cmds, switch = [], []
    for k in range(int(seconds * hz)):
        now = k / hz
        if ex.needs_chunk(now):
            ex.add_chunk(chunk_from(now, bias=rng.normal(0, 0.01, 3)), t_obs=now)
            switch.append(k)
        cmds.append(ex.command(now)[:3])
    jumps = np.linalg.norm(np.diff(np.stack(cmds), axis=0), axis=-1)  # jumps[k-1]: tick k-1 → k
    at = np.zeros(len(jumps), bool)
    at[[k - 1 for k in switch[1:]]] = True
    return float(jumps[at].max()), float(jumps[~at].max())


def test_blending_and_ensembling_shrink_boundary_jumps():
    hard, smooth_motion = boundary_jumps("interpolate")
    assert hard > 3 * smooth_motion  # the synthetic errors make real boundary jumps
    blend, _ = boundary_jumps("blend", blend_s=0.25)
    ens, _ = boundary_jumps("ensemble", ensemble_decay=0.5)
    assert blend < 0.35 * hard, (blend, hard)
    assert ens < 0.75 * hard, (ens, hard)


def test_latency_compensation_drops_past_anchors():
    ex = _ex.ChunkExecutor(_ex.ExecutorConfig(mode="none", control_hz=30, qdur=1.0, gripper_threshold=None))
    a = chunk_from(0.0)
    chunk = ex.add_chunk(a, t_obs=0.0, valid_from=0.1)  # observed at 0, arrived 100 ms later
    np.testing.assert_array_equal(chunk.remaining(), np.arange(3, 30))  # anchors at 1/30, 2/30, 3/30 s are past
    np.testing.assert_array_equal(ex.command(0.1), a[3])

    interp = _ex.ChunkExecutor(_ex.ExecutorConfig(mode="interpolate", control_hz=100, qdur=1.0))
    interp.add_chunk(a, t_obs=0.0, valid_from=0.1)
    np.testing.assert_allclose(interp.command(0.1)[:3], _ex.interpolate(chunk.times, a, [0.11], LAYOUT)[0, :3])


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_async_inference_measures_round_trip_and_asks_early():
    clock, gate, observed = FakeClock(), threading.Event(), []

    def observe():
        observed.append(clock.t)
        return clock.t

    def request(obs):
        gate.wait(5)
        gate.clear()
        clock.t += 0.1  # the round trip: 100 ms of the fake clock
        return chunk_from(obs)

    ex = _ex.ChunkExecutor(_ex.ExecutorConfig(mode="interpolate", control_hz=30, qdur=1.0, horizon_s=0.5))
    with _ex.AsyncInference(ex, request, clock=clock) as run:
        gate.set()
        first = run.step(observe)  # blocks for the first chunk
        assert first is not None and run.rtts == [pytest.approx(0.1)] and run.dropped == [3]
        clock.t = 0.5 - 0.1 - 1e-3  # before horizon - rtt: keep executing
        assert run.step(observe) is not None and observed == [0.0]
        clock.t = 0.4  # horizon 0.5 minus the measured 0.1 s round trip: ask now
        cmd = run.step(observe)  # returns at once with the current chunk's command
        assert observed == [0.0, 0.4] and ex.chunks[-1].t_obs == 0.0
        np.testing.assert_allclose(cmd, ex.command(0.4))
        gate.set()
        run.wait()
        assert ex.chunks[-1].t_obs == 0.4 and ex.chunks[-1].begin == pytest.approx(0.5)
        assert run.dropped == [3, 3]


def test_gripper_snaps_to_the_configured_values_and_bad_configs_are_refused():
    ex = _ex.ChunkExecutor(_ex.ExecutorConfig(mode="interpolate", gripper_values=(-1.0, 1.0)))
    ex.add_chunk(chunk_from(1.0), t_obs=1.0)
    assert ex.command(1.0)[9] == -1.0 and ex.command(1.9)[9] == 1.0
    with pytest.raises(ValueError, match="mode"):
        _ex.ExecutorConfig(mode="smooth")
    with pytest.raises(ValueError, match="horizon_s"):
        _ex.ExecutorConfig(horizon_s=2.0)
    with pytest.raises(ValueError, match="actions \\[t, a\\]"):
        ex.add_chunk(np.zeros(20), t_obs=0.0)
    with pytest.raises(RuntimeError, match="no chunk"):
        _ex.ChunkExecutor().command(0.0)
