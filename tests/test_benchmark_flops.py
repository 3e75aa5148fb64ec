"""benchmarks/shapes.train_step_flops: the MFU numerator counts every layer of a scanned stack; peer_speed's
load-adjusted ratio scales each side by the machine speed measured next to it."""

import dataclasses
import importlib.util
import os

import pytest

from xvla_jax.models import config as mconfig
from xvla_jax.training import step

_spec = importlib.util.spec_from_file_location(
    "bench_shapes", os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "shapes.py")
)
shapes = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(shapes)
_spec = importlib.util.spec_from_file_location(
    "bench_peer_speed", os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks", "peer_speed.py")
)
peer_speed = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(peer_speed)


def _cfg(depth: int, remat: bool = False):
    cfg = mconfig.variant("tiny", num_views=1, text_len=8, image_size=32)
    return dataclasses.replace(cfg, transformer=dataclasses.replace(cfg.transformer, depth=depth, remat=remat))


def _scanned_step_flops(cfg, batch: int) -> float:
    """What XLA's cost analysis says of the step as it runs (stacks deeper than 4 scanned)."""
    s = shapes.one_device_setup(cfg)
    return float(step.lower_train_step(s, batch).cost_analysis()["flops"])


def test_train_step_flops_grow_by_one_layer_per_layer_where_the_scanned_analysis_does_not():
    f5, f6, f7 = (shapes.train_step_flops(_cfg(d), 2) for d in (5, 6, 7))
    per_layer = f6 - f5
    assert per_layer > 0
    assert f7 - f6 == pytest.approx(per_layer, rel=0.01)  # the dropout keys derived per layer add a little
    # the analysis of the scanned program sees one layer whatever the depth: the reason for the unrolled count
    # (only the optimizer's per-parameter arithmetic grows with the depth there)
    assert abs(_scanned_step_flops(_cfg(7), 2) - _scanned_step_flops(_cfg(6), 2)) < 0.1 * per_layer
    # model FLOPs: rematerialization's recomputed forward does not count
    assert shapes.train_step_flops(_cfg(6, remat=True), 2) == pytest.approx(f6, rel=1e-6)


def test_load_adjusted_ratio_counts_a_slowed_side_at_the_speed_it_had():
    # ours took twice torch's wall time while the machine ran at half the speed: the same work per machine second
    assert peer_speed.load_adjusted_ratio(2.0, 1.0, 50e9, 100e9) == pytest.approx(1.0)
    # same speed on both sides: the plain ratio
    assert peer_speed.load_adjusted_ratio(0.45, 0.5, 150e9, 150e9) == pytest.approx(0.9)
    # torch timed on a slowed machine: its time counts less, so ours compares worse than the raw 0.9
    assert peer_speed.load_adjusted_ratio(0.45, 0.5, 150e9, 100e9) == pytest.approx(1.35)


def test_sampling_timings_interleave_the_sides_and_reverse_the_order_every_round():
    calls = []
    fns = {"ours": lambda: calls.append("ours"), "torch": lambda: calls.append("torch")}
    ts = peer_speed.alternate_timings(fns, 4)
    assert calls == ["ours", "torch", "torch", "ours", "ours", "torch", "torch", "ours"]
    assert {k: len(v) for k, v in ts.items()} == {"ours": 4, "torch": 4}


def test_paired_ratio_is_the_median_of_per_round_ratios_and_counts_the_rounds_won():
    ratio, won = peer_speed.paired_ratio([1.0, 3.0, 2.0, 0.5], [2.0, 2.0, 2.0, 2.0])
    assert ratio == pytest.approx(0.75)  # per-round 0.5, 1.5, 1.0, 0.25 -> median of 0.25, 0.5, 1.0, 1.5
    assert won == 2
    with pytest.raises(ValueError, match="equally long"):
        peer_speed.paired_ratio([1.0], [1.0, 2.0])
