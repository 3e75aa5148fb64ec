"""A wall-clock budget for one training run (`config.max_minutes`): stop cleanly when it is spent, and fit the
cosine LR schedule to it.

    budget = Budget.start(exp.max_minutes, fit=schedule_follows_num_steps)   # first thing in `loop.run`
    budget.tick(step)                 # after every step
    if budget.fit_due(step): total = budget.fit_total(step, num_steps)      # at each of FIT_SHARES
    budget.spent()                    # the loop then finishes the step, saves and stops (as on SIGTERM)

The clock starts with the run: data set-up and the first compile count, as they do for the CNN baseline's
`--minutes`. The run ends at the budget or at `num_steps`, whichever comes first.

How the schedule fits: a cosine schedule is defined over steps; its length is an input of the compiled step
(`step.total_steps_input`). Once the loop has run `FIT_AFTER` steps and the first of `FIT_SHARES` of the budget,
it measures its own steps/s (from step `FIT_SKIP` on: the first steps' one-off costs excluded) and sets the
schedule's `total_steps` to the step that rate reaches when the budget ends, from the next step on (nothing is
recompiled). At each later share it measures the rate again, over the steps since the last fit,
and refits when the predicted total moves by more than `REFIT_TOLERANCE` (a shared machine's speed swings 2x
within minutes: one early fit left a run more than half of its steps at the final LR). A refit moves the rest of
the cosine; the LR jumps once, the moments carry over. If the machine gets faster after the last fit, the run
reaches `total_steps` early and trains on at the final LR until the budget ends; if slower, the budget stops the
run before the cosine ends.

Why not a schedule over the elapsed time fraction: the LR of a step would then depend on the machine's load, so a
resumed or repeated run could not follow the same LR per step, and the step would need the clock as an input.
A resumed run gets a fresh budget and fits its schedule from its own step.
"""

from __future__ import annotations

import dataclasses
import time

FIT_SKIP = 5  # steps after the compile not timed (first-call allocations, prefetch filling)
FIT_AFTER = 30  # at least this many steps into the loop before the fit
FIT_SHARES = (0.05, 0.3, 0.55)  # (re)fit once this share of the budget is spent in the loop (first: a rate over
# more than a few seconds; later ones follow the machine's load)
REFIT_TOLERANCE = 0.1  # a later fit applies only when the total moves by more than this fraction

clock = time.monotonic  # tests replace it


@dataclasses.dataclass
class Budget:
    seconds: float  # 0 = no budget
    fit: bool  # fit the LR schedule to the budget (a cosine schedule over num_steps)
    t_start: float
    start_step: int = 0
    t_loop: float = 0.0
    _t_skip: float | None = None
    _fits: int = 0  # fits done (FIT_SHARES)
    _mark: tuple[int, float] | None = None  # (step, time) the rate is measured from

    @classmethod
    def start(cls, max_minutes: float, *, fit: bool) -> Budget:
        return cls(seconds=60.0 * float(max_minutes), fit=bool(fit and max_minutes > 0), t_start=clock())

    @property
    def enabled(self) -> bool:
        return self.seconds > 0

    def left(self) -> float:
        return self.t_start + self.seconds - clock()

    def spent(self) -> bool:
        return self.enabled and self.left() <= 0

    def loop_started(self, step: int) -> None:
        self.start_step, self.t_loop = step, clock()

    def tick(self, step: int) -> None:
        """After each step: starts the rate measurement `FIT_SKIP` steps into the loop."""
        if step - self.start_step == FIT_SKIP:
            self._t_skip = clock()
            self._mark = (step, self._t_skip)

    def fit_due(self, step: int) -> bool:
        return (
            self.fit
            and self._fits < len(FIT_SHARES)
            and self._mark is not None
            and step > self._mark[0]
            and step - self.start_step >= FIT_AFTER
            and clock() - self.t_loop >= FIT_SHARES[self._fits] * self.seconds
        )

    @property
    def first_fit(self) -> bool:
        return self._fits == 0

    def rate(self, step: int) -> float:
        """Steps/s since the last fit (the first: since step `start_step + FIT_SKIP`)."""
        m_step, m_time = self._mark
        return (step - m_step) / max(clock() - m_time, 1e-9)

    def fit_total(self, step: int, num_steps: int) -> tuple[int, float]:
        """(the schedule's total steps, the measured steps/s): where the rate gets when the budget ends, within
        (step, num_steps]. Counts the fit; the next rate is measured from here."""
        rate = self.rate(step)
        self._fits += 1
        self._mark = (step, clock())
        return fit_steps(step, rate, self.left(), num_steps), rate


def worth_refit(first: bool, old_total: int, new_total: int) -> bool:
    """The first fit always applies; a later one when the total moves by more than `REFIT_TOLERANCE`."""
    return first or abs(new_total - old_total) > REFIT_TOLERANCE * max(old_total, 1)


def fit_steps(step: int, steps_per_s: float, seconds_left: float, num_steps: int) -> int:
    """`step` plus the steps `steps_per_s` makes in `seconds_left`, within (step, num_steps]."""
    more = int(max(seconds_left, 0.0) * max(steps_per_s, 0.0))
    return max(min(step + more, num_steps), min(step + 1, num_steps))


def describe(max_minutes: float, fit: bool, num_steps: int) -> str:
    """The start-up line of a budgeted run."""
    again = f", checked again at {', '.join(f'{x:.0%}' for x in FIT_SHARES[1:])}" if len(FIT_SHARES) > 1 else ""
    how = (
        f"the cosine LR schedule is fit to it once {FIT_AFTER} steps and {FIT_SHARES[0]:.0%} of it have run: "
        f"total_steps = the step the measured steps/s reaches when it ends (an input of the compiled step: "
        f"no recompile){again}"
        if fit
        else "the LR schedule is unchanged (constant LR, or an explicit optimizer.total_steps)"
    )
    return (
        f"budget: max_minutes={max_minutes:g} of wall clock from start-up (set-up and compile included); then "
        f"the run finishes the step, saves and stops (or at num_steps={num_steps}); {how}"
    )
