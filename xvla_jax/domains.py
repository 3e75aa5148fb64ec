"""The released X-VLA domain table: which row of the per-domain parameters belongs to which embodiment.

The released checkpoints (github.com/2toINF/X-VLA, `datasets/domain_config.py`) index their soft prompts and
action encoder/decoder rows by these ids; a fine-tune of a released model must feed a known robot its id. Each
entry also records the robot's control rate and the action horizon (seconds covered by one 30-point chunk) of
the upstream data handler, where the code states them, and its weight in the paper's pretraining mixture
(arXiv 2510.10274, App. I). Ids 19-29 are free rows for new embodiments. See docs/xvla.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass(frozen=True)
class ReleasedDomain:
    name: str  # the upstream dataset / robot name
    domain_id: int
    control_hz: float | None = None  # None: not stated in the public code
    qdur: float | None = None  # action horizon in seconds
    pretrain_weight: float = 0.0  # share of the pretraining mixture (0: fine-tuning domain)

    @property
    def dataset_name(self) -> str:
        """The snake-case name our configs and mixtures use ("Droid-Left" -> "droid_left")."""
        return self.name.lower().replace("-", "_")

    def meta(self) -> dict[str, Any]:
        """`{"domain_id", "control_hz", "qdur"}`, leaving out what is unknown (checkpoint `meta["domains"]`)."""
        d: dict[str, Any] = {"domain_id": self.domain_id}
        if self.control_hz is not None:
            d["control_hz"] = self.control_hz
        if self.qdur is not None:
            d["qdur"] = self.qdur
        return d


RELEASED: tuple[ReleasedDomain, ...] = (
    ReleasedDomain("Bridge", 0, 5, 5.0),
    ReleasedDomain("RT1", 1, 3, 10.0),
    ReleasedDomain("Calvin", 2, 30, 1.0),
    ReleasedDomain("libero", 3, 30, 1.0),
    ReleasedDomain("widowx-air", 4, 5, 5.0),
    ReleasedDomain("AIR-AGILEX-HQ", 5, 30, 2.0),
    ReleasedDomain("robotwin2_abs_ee", 6, 30, 1.0),
    ReleasedDomain("robocasa-human", 7, 30, 1.0),
    ReleasedDomain("VLABench", 8, 30, 1.0),
    ReleasedDomain("AGIBOT-challenge", 9),
    ReleasedDomain("AIR-AGILEX", 10, 30, 2.0),
    ReleasedDomain("robomind-franka", 11, 30, 4.0, pretrain_weight=0.10),
    ReleasedDomain("robomind-ur", 12, 30, 4.0, pretrain_weight=0.10),
    ReleasedDomain("Droid-Left", 13, 15, 4.0, pretrain_weight=0.15),
    ReleasedDomain("Droid-Right", 14, 15, 4.0, pretrain_weight=0.15),
    ReleasedDomain("AGIBOT", 15, 30, 4.0, pretrain_weight=0.40),
    ReleasedDomain("robomind-agilex", 16, 30, 4.0, pretrain_weight=0.07),
    ReleasedDomain("robomind-franka-dual", 17, 30, 4.0, pretrain_weight=0.03),
    ReleasedDomain("AIRBOT", 18, 10, 3.0),
)

PRETRAINING: tuple[ReleasedDomain, ...] = tuple(d for d in RELEASED if d.pretrain_weight > 0)
# The paper's pretraining mixture by our dataset names (`data.config.MIXTURES["xvla_pretrain"]`).
PRETRAIN_MIXTURE: dict[str, float] = {d.dataset_name: d.pretrain_weight for d in PRETRAINING}


def by_name(name: str) -> ReleasedDomain:
    """The entry named `name` (upstream spelling or our snake-case dataset name)."""
    for d in RELEASED:
        if name in (d.name, d.dataset_name):
            return d
    raise KeyError(f"no released domain named {name!r}; known: {[d.name for d in RELEASED]}")


def table(num_domains: int) -> dict[str, dict[str, Any]]:
    """`{name: meta}` of the released domains whose id fits a model with `num_domains` rows."""
    return {d.name: d.meta() for d in RELEASED if d.domain_id < num_domains}
