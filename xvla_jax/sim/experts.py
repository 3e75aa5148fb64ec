"""Scripted experts for the Fetch tasks, acting on `FetchEnv` state (`fetch.STATE_FIELDS`).

Each is a small state machine (`reset()` per episode, `act(state) -> action [4]`) in the classic style: Reach
flies to the goal; Push closes the fingers, goes behind the block on the goal line and pushes along it;
PickAndPlace opens, descends over the block, closes, then carries it to the goal; Slide lines up behind the
puck and strikes it towards the goal (the puck then slides; this one is the weakest expert).
"""

from __future__ import annotations

import numpy as np

from xvla_jax.sim import fetch as _fetch

_GAIN = 12.0  # proportional gain: 1 / (0.05 m per unit action) with some overshoot headroom
_OPEN, _CLOSE = 1.0, -1.0


def _move(hand, target, gain=_GAIN) -> np.ndarray:
    return np.clip(gain * (np.asarray(target) - np.asarray(hand)), -1.0, 1.0)


def _split(state):
    s = np.asarray(state, np.float64)
    f = _fetch.STATE_FIELDS
    return s[f["hand"]], float(s[f["gripper"]][0]), s[f["object"]], s[f["goal"]]


class Reach:
    def reset(self) -> None:
        pass

    def act(self, state) -> np.ndarray:
        hand, _, _, goal = _split(state)
        return np.array([*_move(hand, goal), 0.0])


class Push:
    """Behind the block (opposite the goal), at block height, then push through it along the goal line."""

    def __init__(self, standoff: float = 0.06):
        self.standoff = standoff

    def reset(self) -> None:
        self.phase = "behind"

    def act(self, state) -> np.ndarray:
        hand, _, obj, goal = _split(state)
        d = goal[:2] - obj[:2]
        dist = np.linalg.norm(d)
        u = d / max(dist, 1e-6)
        behind = np.array([*(obj[:2] - self.standoff * u), obj[2]])
        if self.phase == "behind":
            above = behind + [0.0, 0.0, 0.06]
            if np.linalg.norm(hand[:2] - behind[:2]) > 0.015:
                return np.array([*_move(hand, above), _CLOSE])
            if hand[2] - obj[2] > 0.01:
                return np.array([*_move(hand, behind), _CLOSE])
            self.phase = "push"
        # push: aim the hand a little past the point that puts the block on the goal; re-line-up if it slips off
        off_line = np.linalg.norm((hand[:2] - obj[:2]) - np.dot(hand[:2] - obj[:2], u) * u)
        if off_line > 0.03 or np.dot(hand[:2] - obj[:2], u) > 0:
            self.phase = "behind"
            return np.array([0.0, 0.0, 1.0, _CLOSE])
        target = np.array([*(goal[:2] - 0.03 * u), obj[2]])
        return np.array([*_move(hand, target, gain=6.0), _CLOSE])


class PickAndPlace:
    def reset(self) -> None:
        self.phase, self.closing = "above", 0

    def act(self, state) -> np.ndarray:
        hand, _, obj, goal = _split(state)
        if self.phase == "above":
            above = obj + [0.0, 0.0, 0.08]
            if np.linalg.norm(hand[:2] - obj[:2]) > 0.01 or abs(hand[2] - above[2]) > 0.03:
                return np.array([*_move(hand, above), _OPEN])
            self.phase = "descend"
        if self.phase == "descend":
            if hand[2] - obj[2] > 0.005:
                return np.array([*_move(hand, obj), _OPEN])
            self.phase = "close"
        if self.phase == "close":
            self.closing += 1
            if self.closing < 4:
                return np.array([0.0, 0.0, 0.0, _CLOSE])
            self.phase = "carry"
        if np.linalg.norm(obj - hand) > 0.05:  # dropped it: start over
            self.phase, self.closing = "above", 0
            return np.array([0.0, 0.0, 1.0, _OPEN])
        return np.array([*_move(hand, goal), _CLOSE])


class Slide:
    """Line up behind the puck, then strike through it towards the goal for a few steps."""

    def reset(self) -> None:
        self.phase, self.strike = "behind", 0

    def act(self, state) -> np.ndarray:
        hand, _, obj, goal = _split(state)
        d = goal[:2] - obj[:2]
        u = d / max(np.linalg.norm(d), 1e-6)
        behind = np.array([*(obj[:2] - 0.07 * u), obj[2]])
        if self.phase == "behind":
            if np.linalg.norm(hand[:2] - behind[:2]) > 0.01:
                return np.array([*_move(hand, behind + [0, 0, 0.05]), _CLOSE])
            if hand[2] - obj[2] > 0.005:
                return np.array([*_move(hand, behind), _CLOSE])
            self.phase = "strike"
        if self.phase == "strike" and self.strike < 6:
            self.strike += 1
            speed = np.clip(np.linalg.norm(d) / 0.6, 0.3, 1.0)  # farther goals get a harder hit
            return np.array([*(speed * u), 0.0, _CLOSE])
        self.phase = "done"
        return np.array([0.0, 0.0, 0.0, _CLOSE])


EXPERTS = {"reach": Reach, "push": Push, "pick_and_place": PickAndPlace, "slide": Slide}


def expert(task_name: str):
    _fetch.task(task_name)
    return EXPERTS[task_name]()
