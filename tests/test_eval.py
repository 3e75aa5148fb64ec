"""`python -m xvla_jax.eval`: params-only restore, per-domain l1, JSON last line."""

import json
import os
import struct

import pytest
from tensorboardX.proto import event_pb2
from training_fixtures import train_config

from xvla_jax import eval as _eval
from xvla_jax import train


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    wd = str(tmp_path_factory.mktemp("run"))
    out = train.main(train_config(num_steps=2, tensorboard=True, **{"eval.num_batches": 1, "eval.batch_size": 8}), wd)
    return wd, out


def test_eval_json_last_line_repeats_the_end_of_training_l1(run, capsys):
    wd, out = run
    res = _eval.main(["--workdir", wd, "--json"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    parsed = json.loads(last)
    assert parsed["step"] == 2 and "mean" in parsed["l1"]
    assert parsed == json.loads(json.dumps(res))
    # the same numbers as the evaluation at the end of training
    for k, v in out["eval"].items():
        assert parsed["l1"][k] == pytest.approx(v, rel=1e-5)


def _tensorboard_tags(logdir: str) -> set[str]:
    """Scalar tags in the TFRecord event files of `logdir` (length, crc, Event proto, crc per record)."""
    tags = set()
    for name in os.listdir(logdir):
        with open(os.path.join(logdir, name), "rb") as f:
            data = f.read()
        pos = 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + n])
            tags |= {v.tag for v in event.summary.value}
            pos += 12 + n + 4
    return tags


def test_training_writes_loss_lr_speed_and_eval_scalars_to_tensorboard(run):
    wd, out = run
    tags = _tensorboard_tags(os.path.join(wd, "tb"))
    for k in ("loss", "grad_norm", "lr/vlm", "lr/core", "samples_per_s", "data_wait_s", "position_loss"):
        assert k in out["train"], k
        assert f"train/{k}" in tags, (k, sorted(tags))
    assert "eval/l1/mean" in tags, sorted(tags)


def test_eval_of_a_missing_step_lists_the_available_ones(run):
    wd, _ = run
    with pytest.raises(FileNotFoundError, match="available"):
        _eval.evaluate_workdir(wd, 123)
