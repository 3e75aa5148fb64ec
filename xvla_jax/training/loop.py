"""One training run of a typed experiment: mesh → data → state (fresh | init checkpoint | resume) → compile → loop.

    result = loop.run(exp, workdir, info, guard)   # {"step", "train": last logged metrics, "eval": last eval}

Resume restores params, optimizer, step, rng and each process's data iterator from the newest step that restores
(damaged newer steps are moved aside, never deleted), so a resumed run reproduces the uninterrupted one exactly.
SIGTERM in the loop finishes the step, saves and stops (`Preempted`); before the loop `guard` (the caller's
`StartupGuard`) handles it.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from xvla_jax import allocator as _allocator
from xvla_jax import checkpoint as _checkpoint
from xvla_jax import distributed as _distributed
from xvla_jax import sharding as _sharding
from xvla_jax.data import skips as _skips
from xvla_jax.models import xvla as _xvla
from xvla_jax.training import budget as _budget
from xvla_jax.training import compile_cache as _compile_cache
from xvla_jax.training import data_setup as _data_setup
from xvla_jax.training import evaluation as _evaluation
from xvla_jax.training import experiment as _experiment
from xvla_jax.training import metrics as _metrics
from xvla_jax.training import run_meta as _run_meta
from xvla_jax.training import run_state as _run_state
from xvla_jax.training import startup_guard as _startup_guard
from xvla_jax.training import state as _state
from xvla_jax.training import step as _step

say = _distributed.say


class Preempted:
    """SIGTERM → finish the current step, save, exit (preemption)."""

    def __init__(self):
        self.flag = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGTERM, self._handle)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _handle(self, signum, frame):
        del signum, frame
        self.flag = True

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGTERM, self._old)


def stop_requested(flag: bool, step: int, log_every: int) -> bool:
    """SIGTERM seen here (one process), or by any process (several: agreed at log steps, so all save together)."""
    if jax.process_count() == 1:
        return flag
    if step % log_every:
        return False
    return bool(np.any(multihost_utils.process_allgather(np.asarray([flag], np.bool_))))


def _describe_params(setup: _state.Setup, mcfg) -> None:
    counts = _xvla.param_counts(_xvla.abstract(mcfg), depth=2)
    say(
        f"params: {counts['total']:,} total; "
        + ", ".join(
            f"{k} {v:,}"
            for k, v in counts.items()
            if k != "total"
            and k.count(".") <= 1
            and k.startswith(("encoder", "transformer"))
            and (k.count(".") == 0 or k.startswith("transformer."))
        )
    )
    trainable = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(setup.abstract.params))
    if trainable != counts["total"]:
        say(f"trainable params: {trainable:,}")
    for line in _sharding.report(setup.model_param_shapes, setup.model_param_shardings):
        say(line)


def set_aside_damaged(mgr: _checkpoint.Manager, damaged, restored: int) -> None:
    """Warn about each damaged step newer than `restored` and move it out of the way of this run's saves."""
    if not damaged:
        return
    for e in damaged:
        say(f"WARNING: {e}; resuming from step {restored} instead")
    if _distributed.is_main_process():
        moved = mgr.set_aside([e.step for e in damaged])
        say(f"WARNING: damaged step(s) kept for inspection in {os.path.dirname(moved[0])} (not deleted)")
    _distributed.barrier("set_aside_damaged")
    mgr.reload()


def fit_schedule(budget: _budget.Budget, step: int, num_steps: int, total_now: int) -> int:
    """The LR schedule's total steps fit to the budget (`training/budget.py`; every process agrees on the smallest
    total): the new total, or `total_now` when a later fit moves it by less than `REFIT_TOLERANCE`."""
    first = budget.first_fit
    total, rate = budget.fit_total(step, num_steps)
    if jax.process_count() > 1:
        total = int(np.min(multihost_utils.process_allgather(np.asarray([total], np.int64))))
    head = f"budget: {rate:.2f} steps/s over the steps to {step}, {budget.left():.0f}s left -> LR schedule total_steps={total}"
    if not _budget.worth_refit(first, total_now, total):
        say(f"{head} (now {total_now}: within {_budget.REFIT_TOLERANCE:.0%}, kept)")
        return total_now
    say(f"{head} (was {total_now}) from step {step + 1} on")
    return total


def run(exp: _experiment.Experiment, workdir: str, info: Any, guard: _startup_guard.StartupGuard) -> dict[str, Any]:
    mcfg, ev = exp.model, exp.eval
    rules = list(exp.mesh.rules)
    # The schedule follows num_steps (no explicit total_steps) and decays: a budget re-fits it to the time.
    sched = exp.optimizer.schedule
    follows = sched.use_cosine_decay and not exp.config.get("optimizer", {}).get("total_steps")
    budget = _budget.Budget.start(exp.max_minutes, fit=follows)
    if budget.enabled:
        say(_budget.describe(exp.max_minutes, budget.fit, exp.num_steps))

    # -- mesh --
    mesh = _run_state.make_mesh(exp.mesh)
    batch_size = exp.batch_size
    _sharding.check_batch_size(batch_size, mesh, rules)
    if batch_size % jax.process_count():
        raise ValueError(f"batch_size={batch_size} is not divisible by process_count={jax.process_count()}")
    local_batch = batch_size // jax.process_count()
    eval_local = ev.batch_size // jax.process_count()
    do_eval = ev.num_batches > 0
    if do_eval:
        _sharding.check_batch_size(ev.batch_size, mesh, rules, what="eval.batch_size")
    say(f"{info.describe()}; platform {jax.devices()[0].platform}; mesh: {dict(mesh.shape)}")
    say(_allocator.describe())
    cache_dir = _compile_cache.enable(exp.compile_cache, workdir, say=say)
    say(f"compile cache: {cache_dir} (--config.compile_cache=off to disable)" if cache_dir else "compile cache: off")

    # -- data --
    dcfg = _data_setup.resolve(exp.data, mcfg, exp.seed, workdir)
    say("data: fake batches (config.fake_data)" if dcfg is None else _data_setup.describe_mixture(dcfg))
    skip_scan = _data_setup.startup_skips(exp.data.skips, dcfg)
    ck = exp.checkpoint
    mgr = _checkpoint.Manager(
        workdir, keep=ck.keep or None, keep_period=ck.keep_period or None, async_save=ck.async_save
    )
    num_shards = _data_setup.data_num_shards(exp.data.num_shards, mgr) if dcfg is not None else 1
    if dcfg is not None:
        say(f"data shards: {num_shards} ({num_shards // jax.process_count()} per process)")
    it = _data_setup.train_iterator(exp.data, mcfg, dcfg, local_batch, num_shards, seed=exp.seed)
    if dcfg is not None and do_eval:
        _data_setup.probe_eval_data(ev, mcfg, dcfg, eval_local, seed=exp.seed)
    names = _data_setup.domain_names(mcfg, dcfg)

    # -- state --
    setup, to_trainable = _run_state.make_setup(exp, mesh)
    _describe_params(setup, mcfg)
    say(f"workdir: {workdir}")
    meta = _run_meta.build_meta(exp, dcfg, workdir)
    meta["data_skips"] = {"scan": skip_scan}
    lora = exp.lora is not None
    if mgr.latest_step() is not None:
        # Resume: params + optimizer + step + rng + this process's data iterator, into this run's shardings,
        # from the newest step that restores completely (damaged newer steps are moved aside, never deleted).
        latest, params, ts, _, damaged = mgr.restore_newest(
            abstract_params=_run_state.abstract_params_item(exp.lora, setup),
            abstract_train_state=_run_state.train_state_item(setup.abstract, lora),
            data_iter=it,
        )
        set_aside_damaged(mgr, damaged, latest)
        state = _run_state.resumed_state(exp.lora, exp.init, setup, to_trainable, params, ts, exp.seed)
        say(f"resumed from {mgr.directory}/{latest}")
        try:
            notice = _run_meta.schedule_notice(mgr.meta(latest).get("config"), exp.optimizer)
        except Exception:  # an unreadable or foreign meta only loses the notice
            notice = None
        if notice:
            say(notice)
    else:
        params, how = _run_state.init_params(exp.init, setup, exp.seed)
        state = _state.create(setup, params, exp.seed, to_trainable=to_trainable)
        say(f"start: {how}")
    start = int(jax.device_get(state.step))

    # -- compile --
    t0 = time.time()
    train_fn = _step.compile_train_step(setup, batch_size)
    say(f"train step compiled in {time.time() - t0:.1f}s")
    total_steps = setup.schedule.total_steps  # the LR schedule's length: a step input the budget may refit
    total_steps_in = _step.total_steps_input(setup, total_steps)
    eval_fn = None

    def run_eval(step: int) -> dict[str, float]:
        nonlocal eval_fn
        if eval_fn is None:
            eval_fn = _step.compile_eval_step(setup, ev.batch_size, num_steps=ev.num_steps)
        res = _evaluation.evaluate(
            setup,
            eval_fn,
            _state.model_params(setup, state),
            _data_setup.eval_iterator(ev, mcfg, dcfg, eval_local, seed=exp.seed),
            names,
            exp.seed,
            batch_size=eval_local,
        )
        say(f"eval step {step}: l1 " + ", ".join(f"{k} {v:.4f}" for k, v in res.items()))
        writer.scalars(step, res, prefix="eval/l1/")
        return res

    # -- loop --
    guard.disarm()  # from here SIGTERM saves and stops (`Preempted`), never interrupts a save
    skip_watch = _skips.Watch(exp.data.skips.max_share)
    writer = _metrics.Writer(
        os.path.join(workdir, "tb"), enabled=exp.tensorboard, jsonl=os.path.join(workdir, "metrics.jsonl")
    )
    acc = _metrics.Accumulator()
    num_steps, log_every = exp.num_steps, exp.log_every
    last_train: dict[str, float] = {}
    last_eval: dict[str, float] = {}
    pbar = None
    if exp.progress_bar and _distributed.is_main_process():
        pbar = tqdm(total=num_steps, initial=start, desc="train", dynamic_ncols=True, file=sys.stderr)
    data_wait = 0.0
    t_log, n_log = time.time(), 0
    step = start
    budget.loop_started(start)
    try:
        if do_eval and ev.every and start == 0:
            last_eval = run_eval(0)  # the baseline the validation curve starts from
        with Preempted() as preempt:
            while step < num_steps:
                t_data = time.time()
                batch = _step.put_batch(setup, next(it))
                data_wait += time.time() - t_data
                state, m = train_fn(state, batch, total_steps_in)
                step += 1
                n_log += 1
                acc.add(step, m)
                budget.tick(step)
                if budget.fit_due(step):
                    fitted = fit_schedule(budget, step, num_steps, total_steps)
                    if fitted != total_steps:
                        total_steps, total_steps_in = fitted, _step.total_steps_input(setup, fitted)
                        meta["schedule_total_steps"] = fitted
                preempted = stop_requested(preempt.flag, step, log_every)
                out_of_time = stop_requested(budget.spent(), step, log_every)
                stop = preempted or out_of_time
                final = step == num_steps or stop
                save_now = final or (ck.every and step % ck.every == 0)
                if step % log_every == 0 or save_now:
                    vals = acc.flush()  # raises NonFiniteError before anything of this window is saved
                    dt = max(time.time() - t_log, 1e-9)
                    vals.update(
                        {
                            "steps_per_s": n_log / dt,
                            "samples_per_s": n_log * batch_size / dt,
                            "data_wait_s": data_wait / n_log,
                        }
                    )
                    writer.scalars(step, vals, prefix="train/")
                    if dcfg is not None:
                        writer.scalars(step, _skips.scalars(_skips.COUNTS.report()), prefix="data/skips/")
                    last_train = vals
                    if pbar is not None:
                        pbar.set_postfix(loss=f"{vals['loss']:.4f}", steps_s=f"{vals['steps_per_s']:.2f}")
                        pbar.update(n_log)
                    t_log, n_log, data_wait = time.time(), 0, 0.0
                if save_now:
                    running = _data_setup.report_running_skips(dcfg, skip_watch, step)
                    mgr.save(
                        step,
                        params=_run_state.params_item(exp.lora, setup, state),
                        train_state=_run_state.train_state_item(state, lora),
                        data_iter=it,
                        meta=dict(meta, data_skips=dict(meta["data_skips"], running=running)),
                    )
                if do_eval and not preempted and ((ev.every and step % ev.every == 0) or final):
                    last_eval = run_eval(step)
                if stop:
                    say(
                        f"SIGTERM: saved step {step}, exiting"
                        if preempted
                        else f"budget: max_minutes={exp.max_minutes:g} spent: saved step {step}, exiting"
                    )
                    break
    finally:
        if pbar is not None:
            pbar.close()
        mgr.close()  # waits for in-flight (good) saves
        writer.close()
        if hasattr(it, "close"):
            it.close()
    return {"step": step, "train": last_train, "eval": last_eval}
