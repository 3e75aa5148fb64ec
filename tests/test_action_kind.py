"""Per-domain action kind (absolute targets vs commands at step t) and proprio selection with its own standardization."""

from __future__ import annotations

import functools

import data_fixtures as F
import numpy as np
import pytest

from xvla_jax.data import config as _config
from xvla_jax.data import images as _images
from xvla_jax.data import resample as _resample
from xvla_jax.data import rlds as _rlds
from xvla_jax.data import samples as _samples
from xvla_jax.data import synthetic as _synthetic

T = 7  # steps per episode
ACT, STATE = 3, 6  # command width; state = [hand xyz, gripper, 2 other values]


def _step(i: int, cmd) -> dict:
    img = _images.encode(np.full((F.IMAGE, F.IMAGE, 3), 10 * i, np.uint8))
    state = np.array([i, 10 + i, 20 + i, 0.5, -1.0, -2.0], np.float32)
    return {
        "observation": {"image": img, "state": state},
        "action": np.asarray(cmd, np.float32),
        "language_instruction": "push the block",
        "reward": np.float32(0),
        "is_first": i == 0,
        "is_last": i == T - 1,
        "is_terminal": i == T - 1,
    }


@functools.cache
def _data_dir() -> str:
    """One episode: commands (i, -i, 0) except a zero command at steps 2-3 (a pause that must be kept)."""
    cmds = [(0.0, 0.0, 0.0) if i in (2, 3) else (float(i), -float(i), 0.0) for i in range(T)]
    out = f"{F._root()}/action_kind"
    feats = _synthetic.rlds_features(("image",), ACT, F.IMAGE, state_dim=STATE)

    def gen():
        yield "ep0", {"steps": [_step(i, c) for i, c in enumerate(cmds)], "episode_metadata": {"episode_id": 0}}

    _synthetic.write_rlds(out, "cmds", feats, {"train": gen})
    return out


def _spec(**kw) -> _config.DomainSpec:
    d = {
        "name": "cmds",
        "tfds_name": "cmds",
        "data_dir": _data_dir(),
        "domain_id": 0,
        "action_mode": "auto",
        "real_action_dim": ACT,
        "standardize": "auto",
        "proprio_key": "state",
        "proprio_dims": (0, 1, 2, 3),
        "control_hz": 10.0,
        "qdur": 0.3,
        "action_kind": "delta",
        "eval_fraction": 0.0,
    }
    d.update(kw)
    return _config.DomainSpec.from_dict(d)


def test_command_chunk_starts_at_t_and_pads_past_the_end():
    traj = np.arange(5 * 2, dtype=np.float32).reshape(5, 2)
    chunk, valid = _resample.command_chunk(traj, 3, 4)
    np.testing.assert_array_equal(chunk, [[6, 7], [8, 9], [0, 0], [0, 0]])
    np.testing.assert_array_equal(valid, [True, True, False, False])
    with pytest.raises(IndexError, match="frame 5"):
        _resample.command_chunk(traj, 5, 4)


def test_delta_domain_keeps_pauses_and_masks_the_padded_tail():
    ep = _rlds.DomainReader(_spec()).read(0)
    assert ep.num_static == 0 and list(ep.frames) == list(range(T - 1))  # the zero commands at 2, 3 stay
    np.testing.assert_allclose(ep.proprio[4, :5], [4, 14, 24, 0.5, 0.0])  # dims 0..3 of the state, zero-padded
    s = _samples.frame_sample(ep, 4, _spec(), chunk_len=4, text_ids=np.zeros(3, np.int32))
    np.testing.assert_allclose(s["actions"][:, :ACT], [[4, -4, 0], [5, -5, 0], [6, -6, 0], [0, 0, 0]])
    assert s["action_mask"][:3, :ACT].all() and not s["action_mask"][3].any() and not s["action_mask"][:, ACT:].any()


def test_absolute_domain_keeps_the_reference_resampling():
    spec = _spec(action_kind="absolute", proprio_key=None, proprio_dims=())
    ep = _rlds.DomainReader(spec).read(0)
    want = _resample.moving_frames(ep.t, ep.traj, spec.qdur)
    np.testing.assert_array_equal(ep.frames, want)
    assert ep.num_static == 1  # step 2 -> 3 does not move: dropped, as the reference does
    s = _samples.frame_sample(ep, 5, spec, chunk_len=3, text_ids=np.zeros(3, np.int32))
    prop, acts = _resample.resample(ep.t, ep.traj, 5, spec.qdur, 4)
    np.testing.assert_allclose(s["actions"], acts)
    np.testing.assert_allclose(s["proprio"], prop)
    assert s["action_mask"][:, :ACT].all()  # end-of-episode windows are compressed, never masked


def test_proprio_selection_with_its_own_standardization():
    spec = _spec(proprio_dims=(0, 1, 2, 4, 5, 3), proprio_standardize="auto")
    np.testing.assert_allclose(
        _rlds.standardize_proprio(spec, np.array([1.0, 2, 3, 0.5, 7, 8]))[:7], [1, 2, 3, 7, 8, 0.5, 0]
    )
    with pytest.raises(ValueError, match="last dim must exceed 5"):
        _rlds.standardize_proprio(spec, np.zeros(4))
    # A pose proprio ([xyz, euler, grip]) picked out of a wider state, for a domain whose actions are commands.
    euler = _spec(proprio_dims=tuple(range(7)), proprio_standardize="ee_euler")
    out = _rlds.standardize_proprio(euler, np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 99.0]))
    np.testing.assert_allclose(out[:10], [0.1, 0.2, 0.3, 1, 0, 0, 1, 0, 0, 1], atol=1e-6)
    with pytest.raises(ValueError, match="expected last dim 7"):
        _rlds.standardize_proprio(_spec(proprio_standardize="ee_euler"), np.zeros(6))
    with pytest.raises(ValueError, match="distinct"):
        _spec(proprio_dims=(0, 0))


def test_delta_needs_auto_mode_and_a_proprio_key():
    with pytest.raises(ValueError, match="action_kind='delta' needs"):
        _spec(proprio_key=None, proprio_dims=())
    with pytest.raises(ValueError, match="action_kind='delta' needs"):
        _spec(action_mode="ee6d", real_action_dim=20, standardize="ee6d")
    with pytest.raises(ValueError, match="action_kind="):
        _spec(action_kind="velocity")
    with pytest.raises(ValueError, match="select from proprio_key"):
        _spec(action_kind="absolute", proprio_key=None)
