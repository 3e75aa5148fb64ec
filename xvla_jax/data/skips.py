"""Skipped data in aggregate: per dataset and reason, counted by the readers' callers, summarized for people.

Episodes are skipped whole ('empty', 'one_step', 'bad_values': `rlds.BadEpisode`); within a read episode,
candidate frames where the robot does not move are dropped ('static'). A dataset that is nearly all static
trains on a few frames per episode without any error, so the trainer prints these totals at start-up (a first
pass over the first `scan_episodes` training episodes of each dataset: `scan`) and as it goes (`COUNTS`, what
this process read), writes them to the metrics and the checkpoint meta, and warns loudly when a dataset loses
more than `max_share` of its episodes or frames.

`COUNTS` is per process: with `data.num_workers > 0` the reads happen in Grain worker processes, whose counts
stay there (the start-up scan is exact either way).
"""

from __future__ import annotations

import collections
import threading
from typing import Any

from xvla_jax.data import config as _config
from xvla_jax.data import readers as _readers
from xvla_jax.data import rlds as _rlds

REASONS = ("empty", "one_step", "bad_values")  # reasons an episode is skipped whole


class SkipCounter:
    """Thread-safe counts per dataset: episodes read, episodes skipped by reason, candidate and static frames."""

    def __init__(self):
        self._lock = threading.Lock()
        self._c: collections.Counter = collections.Counter()  # (dataset, field) -> count

    def episode(self, dataset: str, *, candidates: int, static: int) -> None:
        """An episode read and used: `candidates` frames could be sampled, `static` of them were dropped."""
        with self._lock:
            self._c[(dataset, "episodes")] += 1
            self._c[(dataset, "frames")] += int(candidates)
            self._c[(dataset, "static")] += int(static)

    def skipped(self, dataset: str, reason: str) -> None:
        """An episode skipped whole (`rlds.BadEpisode.reason`)."""
        with self._lock:
            self._c[(dataset, "episodes")] += 1
            self._c[(dataset, "skipped:" + reason)] += 1

    def reset(self) -> None:
        with self._lock:
            self._c.clear()

    # Grain's multiprocess workers pickle the pipeline (and so this counter): carry the counts, not the lock.
    def __getstate__(self) -> dict[str, Any]:
        with self._lock:
            return {"_c": collections.Counter(self._c)}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._lock = threading.Lock()
        self._c = state["_c"]

    def report(self) -> dict[str, dict[str, Any]]:
        """`{dataset: {"episodes", "skipped": {reason: n}, "frames", "static", "episode_share", "frame_share"}}`."""
        with self._lock:
            items = list(self._c.items())
        by: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
        for (ds, field), n in items:
            by[ds][field] = n
        return {ds: _entry(c) for ds, c in sorted(by.items())}


def _entry(c: collections.Counter) -> dict[str, Any]:
    skipped = {k.split(":", 1)[1]: n for k, n in sorted(c.items()) if k.startswith("skipped:")}
    episodes, frames, static = c["episodes"], c["frames"], c["static"]
    return {
        "episodes": episodes,
        "skipped": skipped,
        "frames": frames,
        "static": static,
        "episode_share": sum(skipped.values()) / episodes if episodes else 0.0,
        "frame_share": static / frames if frames else 0.0,
    }


COUNTS = SkipCounter()  # what this process's pipeline read so far


def scan(cfg: _config.DataConfig, max_episodes: int) -> dict[str, dict[str, Any]]:
    """Counts over the first `max_episodes` (-1: all) training episodes of each dataset (images not decoded)."""

    counter = SkipCounter()
    for spec in cfg.domains:
        reader = _readers.open_reader(spec, spec.split)
        train_idx, _ = _rlds.split_indices(spec, len(reader))
        idx = list(train_idx) if max_episodes < 0 else list(train_idx)[:max_episodes]
        for i in idx:
            try:
                ep = reader.read(i, with_images=False)
            except _rlds.BadEpisode as e:
                counter.skipped(spec.name, e.reason)
                continue
            counter.episode(spec.name, candidates=len(ep.frames) + ep.num_static, static=ep.num_static)
    return counter.report()


def lines(report: dict[str, dict[str, Any]], what: str) -> list[str]:
    """One line per dataset: `data skips (<what>): <name>: 3 of 40 episodes skipped (...), 90 of 1000 frames static`."""
    out = []
    for ds, e in report.items():
        why = ", ".join(f"{r} {n}" for r, n in e["skipped"].items())
        out.append(
            f"data skips ({what}): {ds}: {sum(e['skipped'].values())} of {e['episodes']} episodes skipped"
            f"{f' ({why})' if why else ''}, {e['static']} of {e['frames']} candidate frames static "
            f"({100 * e['frame_share']:.1f}%)"
        )
    return out


def line(report: dict[str, dict[str, Any]], what: str) -> str:
    """All datasets in one line: `data skips (<what>): a 0/24 episodes skipped, 21.8% frames static; b ...`."""
    parts = [
        f"{ds} {sum(e['skipped'].values())}/{e['episodes']} episodes skipped, {100 * e['frame_share']:.1f}% "
        f"frames static"
        for ds, e in report.items()
    ]
    return f"data skips ({what}): " + ("; ".join(parts) or "nothing read yet")


def _warnings(report: dict[str, dict[str, Any]], max_share: float) -> list[tuple[tuple[str, str], str]]:
    out = []
    for ds, e in report.items():
        for kind, share in (("episodes", e["episode_share"]), ("candidate frames", e["frame_share"])):
            if e["episodes"] and share > max_share:
                hint = (
                    "check its values and standardization (on_bad_values='error' names the first bad one)"
                    if kind == "episodes"
                    else "the robot barely moves in most frames: check the action key, its units and qdur "
                    "(a frame is static when the trajectory does not move over the next qdur seconds)"
                )
                line = (
                    f"WARNING: dataset {ds!r} loses {100 * share:.0f}% of its {kind} (more than "
                    f"skips.max_share={max_share:g}): {hint}"
                )
                out.append(((ds, kind), line))
    return out


def warnings(report: dict[str, dict[str, Any]], max_share: float) -> list[str]:
    """A loud line for each dataset losing more than `max_share` of its episodes or frames."""
    return [line for _, line in _warnings(report, max_share)]


class Watch:
    """Remembers which loud warnings were given, so a running check repeats none of them."""

    def __init__(self, max_share: float):
        self.max_share = max_share
        self._given: set[tuple[str, str]] = set()

    def new_warnings(self, report: dict[str, dict[str, Any]]) -> list[str]:
        out = []
        for key, line in _warnings(report, self.max_share):
            if key not in self._given:
                self._given.add(key)
                out.append(line)
        return out


def scalars(report: dict[str, dict[str, Any]]) -> dict[str, float]:
    """Flat `{"<dataset>/episode_share": x, "<dataset>/skipped_<reason>": n, ...}` for metrics / TensorBoard."""
    out: dict[str, float] = {}
    for ds, e in report.items():
        out[f"{ds}/episode_share"] = float(e["episode_share"])
        out[f"{ds}/frame_share"] = float(e["frame_share"])
        for r in REASONS:
            out[f"{ds}/skipped_{r}"] = float(e["skipped"].get(r, 0))
    return out
