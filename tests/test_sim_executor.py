"""The sim eval's `--executor` modes: exact action sequences on a fake env, and a tiny real Fetch run per mode."""

from __future__ import annotations

import os

import numpy as np
import pytest

from xvla_jax.sim import eval as _eval
from xvla_jax.sim import fetch as _fetch

CHUNK = 6


class FakeEnv:
    """Records the actions it is sent; the observation's state[0] counts the steps; never succeeds."""

    sent: list[list[np.ndarray]] = []

    def __init__(self, task_name, *, image_size, views=("image",)):
        assert tuple(views) == ("image",)  # an actor without a `views` attribute gets the main camera only
        self.steps, self.actions = 0, []
        FakeEnv.sent.append(self.actions)

    def _obs(self):
        return {"image": np.zeros((4, 4, 3), np.uint8), "state": np.full(10, float(self.steps)), "instruction": "x"}

    def reset(self, seed):
        return self._obs()

    def step(self, a):
        self.actions.append(np.asarray(a))
        self.steps += 1
        return self._obs(), False

    @property
    def done(self):
        return self.steps >= 10

    def close(self):
        pass


def planner(observations):
    """Chunk row k observed at step s is [s, k, 1, 0]: each executed action says which chunk and anchor it is."""
    return [np.array([[o["state"][0], k, 1.0, 0.0] for k in range(CHUNK)], np.float32) for o in observations]


def run(monkeypatch, mode, exec_steps, **kw) -> np.ndarray:
    monkeypatch.setattr(_fetch, "FetchEnv", FakeEnv)
    FakeEnv.sent = []
    out = _eval.run_task(planner, "reach", 2, exec_steps=exec_steps, executor=mode, **kw)
    a, b = (np.stack(x) for x in FakeEnv.sent)
    np.testing.assert_array_equal(a, b)  # lock-step episodes see the same plans
    assert len(a) == 10 and a.dtype == np.float32
    return a, out["replans"]


def test_each_executor_mode_commands_the_expected_setpoints_on_a_fake_env(monkeypatch):
    a, replans = run(monkeypatch, "none", 4)
    want = [[s - s % 4, s % 4, 1, 0] for s in range(10)]  # chunk[:4] of the plan made every 4 steps
    np.testing.assert_array_equal(a, want)
    assert replans == 3
    np.testing.assert_array_equal(run(monkeypatch, "interpolate", 4)[0], want)  # one step per anchor: the same
    a, replans = run(monkeypatch, "none", 8)  # --exec beyond the chunk: the whole chunk, then a new plan
    np.testing.assert_array_equal(a[:, :2], [[s - s % CHUNK, s % CHUNK] for s in range(10)])
    assert replans == 2

    # Blend over 3 steps after each switch at s = 4, 8: step s commands the setpoint for s + 1, whose weight on
    # the new chunk is (s + 1 - 4) / 3; the previous chunk (observed at 0) contributes its anchor s.
    a, _ = run(monkeypatch, "blend", 4, blend_steps=3)
    for s, w in ((4, 1 / 3), (5, 2 / 3)):
        np.testing.assert_allclose(a[s], (1 - w) * np.array([0, s, 1, 0]) + w * np.array([4, s - 4, 1, 0]), rtol=1e-6)
    np.testing.assert_allclose(a[6], [4, 2, 1, 0])  # fade done: the new chunk alone
    np.testing.assert_allclose(a[:4], want[:4])

    # Ensemble, re-planning every step: step s averages the anchors for s of the chunks observed at s-5..s,
    # weights exp(-0.01 i) with i = 0 the oldest.
    a, replans = run(monkeypatch, "ensemble", 1)
    assert replans == 10
    for s in (0, 3, 7):
        obs = np.arange(max(0, s - CHUNK + 1), s + 1)  # chunks still covering step s
        w = np.exp(-_eval.ENSEMBLE_DECAY * np.arange(len(obs)))
        np.testing.assert_allclose(a[s, :2], [w @ obs / w.sum(), w @ (s - obs) / w.sum()], rtol=1e-6)

    with pytest.raises(ValueError, match="executor='slerp'"):
        _eval.run_task(planner, "reach", 1, exec_steps=4, executor="slerp")


def test_every_executor_runs_the_reach_expert_to_success():
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium_robotics")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from xvla_jax.sim import experts as _experts

    def expert_fn(observations):  # the scripted expert's current action, repeated over a 4-step chunk
        return [np.stack([_experts.expert("reach").act(o["state"])] * 4) for o in observations]

    for mode in _eval.EXECUTORS:
        res = _eval.run_episodes(
            expert_fn,
            ["reach"],
            1,
            exec_steps=1 if mode == "ensemble" else 2,
            executor=mode,
            image_size=16,
            progress=False,
        )
        assert res["success"] == {"reach": 1.0} and res["executor"] == mode, (mode, res)
