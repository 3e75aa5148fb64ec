"""Window shuffle across trajectories, checkpointable (same semantics as grain's WindowShuffleIterDataset).

Tumbling windows of `window_size` elements, each permuted with `np.random.default_rng([seed, window_index])`.
The state is the parent's state at the window start plus the position in the window, so a restore re-reads one
window and continues exactly. Reimplemented because grain 0.2.18's version calls `index_shuffle` once per
element, which costs ~1.3 ms per element for small windows (64) on this CPU.
"""

from __future__ import annotations

import copy

import grain
import numpy as np


class WindowShuffleIterDataset(grain.IterDataset):
    def __init__(self, parent: grain.IterDataset, *, window_size: int, seed: int):
        super().__init__(parent)
        if window_size < 1:
            raise ValueError(f"window_size={window_size} must be >= 1")
        self._window_size, self._seed = window_size, seed

    def __iter__(self) -> grain.DatasetIterator:
        return _WindowShuffleIterator(self._parent.__iter__(), self._window_size, self._seed)

    def __str__(self) -> str:
        return f"WindowShuffleIterDataset(window_size={self._window_size})"


class _WindowShuffleIterator(grain.DatasetIterator):
    def __init__(self, parent: grain.DatasetIterator, window_size: int, seed: int):
        super().__init__(parent)
        self._window_size, self._seed = window_size, seed
        self._window_index = 0
        self._pos = 0
        self._window: list = []
        self._start_state = self._parent.get_state()
        self._exhausted = False

    def _fill(self):
        self._window = []
        try:
            for _ in range(self._window_size):
                self._window.append(next(self._parent))
        except StopIteration:
            self._exhausted = True
        perm = np.random.default_rng([self._seed, self._window_index]).permutation(len(self._window))
        self._window = [self._window[i] for i in perm]

    def __next__(self):
        if self._pos >= len(self._window):
            if self._exhausted:
                raise StopIteration
            if self._window:
                self._window_index += 1
            self._start_state = self._parent.get_state()
            self._fill()
            self._pos = 0
            if not self._window:
                raise StopIteration
        x = self._window[self._pos]
        self._window[self._pos] = None  # release memory early
        self._pos += 1
        return x

    def get_state(self):
        return {
            "parent_window_start_state": copy.deepcopy(self._start_state),
            "window_index": self._window_index,
            "pos_in_window": self._pos,
        }

    def set_state(self, state):
        self._start_state = copy.deepcopy(state["parent_window_start_state"])
        self._parent.set_state(self._start_state)
        self._window_index, self._exhausted = state["window_index"], False
        self._fill()
        self._pos = min(state["pos_in_window"], len(self._window))
        for i in range(self._pos):
            self._window[i] = None

    def __str__(self) -> str:
        return "WindowShuffleIterator"
