"""SIGTERM before the training loop runs (data set-up, restore, compile): stop at once, cleanly.

The loop's own handler (`train._Preempted`) finishes the step and saves. Before the loop nothing has been
trained, so there is nothing to save: the guard turns SIGTERM into `StartupInterrupted`, which `train.main`
reports as one line saying nothing was lost. After `disarm()` (the loop started) SIGTERM is only recorded,
so it can never interrupt a save in progress.
"""

from __future__ import annotations

import signal
from typing import Self


class StartupInterrupted(BaseException):  # not Exception: `except Exception` blocks must not eat it
    """SIGTERM arrived before the training loop started."""


class StartupGuard:
    """`with StartupGuard() as g: ...; g.disarm()`; installs the SIGTERM handler first thing."""

    def __init__(self):
        self.armed = True
        self.received = False
        self._old = None
        self._installed = False

    def _handle(self, signum, frame):
        del signum, frame
        self.received = True
        if self.armed:
            self.armed = False  # a second SIGTERM during the clean-up does not interrupt it
            raise StartupInterrupted()

    def disarm(self) -> None:
        self.armed = False

    def __enter__(self) -> Self:
        try:
            self._old = signal.signal(signal.SIGTERM, self._handle)
            self._installed = True
        except ValueError:  # not the main thread: no signal handling
            self._installed = False
        return self

    def __exit__(self, *exc) -> None:
        if self._installed:
            signal.signal(signal.SIGTERM, self._old)
