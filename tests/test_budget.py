"""`config.max_minutes` (training/budget.py): the run stops cleanly when the budget is spent, and a cosine schedule
over num_steps is fit to the measured steps/s."""

import os

import pytest
from training_fixtures import persistent_compile_cache, train_config

from xvla_jax import checkpoint, plot, train
from xvla_jax.training import budget, data_setup, experiment, schedule, step


@pytest.fixture(scope="module", autouse=True)
def _compile_cache(tmp_path_factory):
    # the first train step is the same in both runs: compiled once (persistent cache, this module only)
    with persistent_compile_cache(tmp_path_factory.mktemp("jax_cache")):
        yield


def test_fit_steps_is_the_rate_times_the_time_left_within_num_steps():
    assert budget.fit_steps(30, 10.0, 7.0, 1000) == 100
    assert budget.fit_steps(30, 10.0, 7.0, 80) == 80  # num_steps stays an upper bound
    assert budget.fit_steps(30, 10.0, -5.0, 1000) == 31  # no time left: one more step, never behind the step
    assert budget.fit_steps(80, 10.0, 7.0, 80) == 80


def test_negative_max_minutes_is_refused_by_name():
    with pytest.raises(ValueError, match="max_minutes"):
        experiment.from_config(train_config(max_minutes=-1.0))


def test_spent_budget_saves_a_final_checkpoint_and_stops(tmp_path):
    wd = str(tmp_path)
    out = train.main(train_config(num_steps=1000, max_minutes=1e-6, **_COSINE), wd)
    assert out["step"] == 1 and checkpoint.latest_step(wd) == 1


_COSINE = {  # one train-step compile shared by both runs (same shapes and schedule until the fit)
    "optimizer.use_cosine_decay": True,
    "optimizer.total_steps": 0,  # the schedule follows num_steps, so the budget may re-fit it
    "optimizer.warmup_steps": 2,
    "checkpoint.every": 1000,
    "log_every": 5,
}


class _Ticking:
    """The trainer's data iterator with a fake clock that advances `dt` per batch (the budget's clock)."""

    def __init__(self, it, clock, dt):
        self._it, self._clock, self._dt, self._n = it, clock, dt, 0

    def __next__(self):
        self._n += 1
        self._clock["t"] += self._dt(self._n) if callable(self._dt) else self._dt
        return next(self._it)

    def __getattr__(self, name):
        return getattr(self._it, name)


def _fake_clock(monkeypatch, shares, dt) -> None:
    """The budget's clock advances `dt` (seconds, or a function of the batch number) per batch; fits at `shares`
    of the budget, 2 steps skipped, 10 before the first fit."""
    clock = {"t": 0.0}
    monkeypatch.setattr(budget, "clock", lambda: clock["t"])
    monkeypatch.setattr(budget, "FIT_SKIP", 2)
    monkeypatch.setattr(budget, "FIT_AFTER", 10)
    monkeypatch.setattr(budget, "FIT_SHARES", shares)
    orig = data_setup.train_iterator
    monkeypatch.setattr(data_setup, "train_iterator", lambda *a, **k: _Ticking(orig(*a, **k), clock, dt))


def _last_lr_row(wd: str) -> dict:
    return [r for r in plot.read_metrics(os.path.join(wd, "metrics.jsonl")) if "train/lr/core" in r][-1]


def _mean_lr(total_steps: int, steps: range) -> float:
    """The core LR of a cosine over `total_steps` averaged over `steps` (the logged LR is a window's mean)."""
    c = schedule.ScheduleConfig(lr=1e-3, warmup_steps=2, use_cosine_decay=True, total_steps=total_steps)
    return sum(float(schedule.group_lrs(s, c)["core"]) for s in steps) / len(steps)


def test_cosine_schedule_is_fit_to_the_measured_rate_and_the_run_ends_with_it(tmp_path, monkeypatch):
    _fake_clock(monkeypatch, (0.0, 0.2), 0.1)  # the second fit: same rate, total kept
    wd = str(tmp_path)
    # 10 steps/s (0.1 s per batch); fit at step 10 (t = 1.0 s): 2.0 s left -> 20 more steps -> total 30
    out = train.main(train_config(num_steps=1000, max_minutes=3.0 / 60, **_COSINE), wd)
    assert out["step"] == 30 and checkpoint.latest_step(wd) == 30
    last, window = _last_lr_row(wd), range(25, 30)  # the window's steps: state.step 25..29
    assert last["step"] == 30 and last["train/lr/core"] == pytest.approx(_mean_lr(30, window), rel=1e-5)
    assert _mean_lr(30, window) < 0.5 * _mean_lr(1000, window)  # the fit changed the LR


def test_a_later_fit_follows_a_change_of_speed_without_a_recompile(tmp_path, monkeypatch):
    # 1/8 s per batch for the first 10 batches, then twice as fast (the other jobs on the machine ended); binary
    # fractions, so the fake clock adds up exactly
    _fake_clock(monkeypatch, (0.0, 0.5), lambda n: 0.125 if n <= 10 else 0.0625)
    compiles = []
    compile_train_step = step.compile_train_step
    monkeypatch.setattr(step, "compile_train_step", lambda *a, **k: compiles.append(1) or compile_train_step(*a, **k))
    wd = str(tmp_path)
    # fit 1 at step 10 (t = 1.25): 8 steps/s, 2.75 s left -> total 32; fit 2 at step 22 (t = 2.0, half the
    # budget): 16 steps/s since step 10, 2.0 s left -> total 54, and the run ends there with the budget
    out = train.main(train_config(num_steps=1000, max_minutes=4.0 / 60, **_COSINE), wd)
    assert out["step"] == 54 and checkpoint.latest_step(wd) == 54
    last = _last_lr_row(wd)
    assert last["step"] == 54 and last["train/lr/core"] == pytest.approx(_mean_lr(54, range(50, 54)), rel=1e-5)
    assert len(compiles) == 1  # both fits ran the step compiled at start-up: the schedule's length is its input


def test_refit_tolerance():
    assert budget.worth_refit(True, 1000, 1000)  # the first fit always applies
    assert not budget.worth_refit(False, 1000, 1080)
    assert budget.worth_refit(False, 1000, 1200) and budget.worth_refit(False, 1000, 700)
