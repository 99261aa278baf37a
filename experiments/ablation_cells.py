"""The ablation's cells (:mod:`experiments.ablation`): one setting of every factor each, and
its presets."""

from __future__ import annotations

import dataclasses
import json

from experiments import crosswalk_methods as cm
from experiments import fisheries_methods as fm
from experiments.common import shifted_seeds

PRESETS = {
    "full": {
        "seeds": 10,
        "single": 500_000,
        "correction": 500_000,
        "dqn": 1_000_000,
        "eval_every": 20_000,
        "episodes": 1000,
        "learner": {},
        "fisheries": "full",
    },
    "quick": {
        "seeds": 3,
        "single": 100_000,
        "correction": 60_000,
        "dqn": 200_000,
        "eval_every": 20_000,
        "episodes": 1000,
        "learner": {},
        "fisheries": "quick",
    },
    "tiny": {  # for tests: seconds of training
        "seeds": 2,
        "single": 6_000,
        "correction": 2_000,
        "dqn": 6_000,
        "eval_every": 2_000,
        "episodes": 50,
        "learner": {"train_start": 500, "buffer_size": 8_000, "target_update": 1_000},
        "num_envs": 4,
        "fisheries": "tiny",
        # Compiling is most of a tiny run (4.5 min with the earlier cell as well): the default
        # and one factor of the method (w, which shares the default's programs), one fisheries
        # factor. The environment factors' code path is the default's with another env.
        "cells": ["default", "w=0.1"],
        "fisheries_cells": ["default", "delta_init=zero"],
    },
}
# The paper's best schedules (exploration fraction, final epsilon), as F5 uses them.
SCHEDULES = {
    "single": (0.5, 0.01),
    "dqn": (0.5, 0.01),
    "maxsum_correction": (0.2, 0.0),
    "maxmin_correction": (0.0, 0.01),
}


@dataclasses.dataclass(frozen=True)
class CrosswalkCell:
    """One setting of every crosswalk factor."""

    env: str = "paper"
    timeout_terminal: bool = False
    fuse_slots: str = "all"
    delta_init: str = "random"
    weight: float = 1.0

    @property
    def learning(self) -> str:
        """The single networks and DQN runs a cell shares with every cell of the same key."""
        return f"{self.env}{'_terminal' if self.timeout_terminal else ''}"

    @property
    def correction(self) -> cm.CorrectionSettings:
        return cm.CorrectionSettings(self.weight, self.delta_init, self.fuse_slots)

    @property
    def fusions(self) -> tuple[str, ...]:
        # Under max-min the two fuse_slots levels give the same values: max-sum only.
        return ("maxsum",) if self.fuse_slots != "all" else ("maxsum", "maxmin")


CROSSWALK_CELLS = {
    "default": CrosswalkCell(),
    "env=released_2019": CrosswalkCell(env="released_2019"),
    "timeout_terminal": CrosswalkCell(timeout_terminal=True),
    "fuse_slots=seen_plus_one": CrosswalkCell(fuse_slots="seen_plus_one"),
    "delta_init=zero": CrosswalkCell(delta_init="zero"),
    "w=0.1": CrosswalkCell(weight=0.1),
    "earlier": CrosswalkCell(env="released_2019", delta_init="zero", weight=0.1),
}


@dataclasses.dataclass(frozen=True)
class FisheriesCell:
    reward: str = "global_sum"
    delta_init: str = "random"
    lam: float = 0.0

    @property
    def correction(self) -> fm.CorrectionSettings:
        return fm.CorrectionSettings(self.reward, self.delta_init)


FISHERIES_CELLS = {
    "default": FisheriesCell(),
    "reward=global_mean": FisheriesCell(reward="global_mean"),
    "reward=individual": FisheriesCell(reward="individual"),
    "delta_init=zero": FisheriesCell(delta_init="zero"),
    f"lambda={fm.REGULARIZATION:g}": FisheriesCell(lam=fm.REGULARIZATION),
    "earlier": FisheriesCell(reward="individual", delta_init="zero"),
}
CROSSWALK_METRICS = ("success", "crash", "timeout", "time_to_cross", "safe")


def crosswalk_cells(preset: dict) -> list[str]:
    """The crosswalk cells a preset runs (every one unless it lists some)."""
    return preset.get("cells", list(CROSSWALK_CELLS))


def fisheries_cells(preset: dict) -> list[str]:
    return preset.get("fisheries_cells", list(FISHERIES_CELLS))


# The ablation draws its seeds under base seed 1, clear of ``experiments.reproduce``'s base
# seed 0: its default cell is then a second, independent draw of the claims the full run
# measures (#8's verdict-stability table).
BASE_SEED = 1


def preset_for(name: str, seeds: int | None = None, base_seed: int = BASE_SEED) -> dict:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}: one of {sorted(PRESETS)}")
    preset = json.loads(json.dumps(PRESETS[name]))
    if seeds is not None:
        preset["seeds"] = seeds
    shifted_seeds(base_seed, preset["seeds"])  # refuses a bad base seed
    return {**preset, "select": "best", "base_seed": base_seed}


def safe(m: dict) -> float:
    """1 for a collision-free policy with at least 99% success, else 0."""
    return float(m["crash"] == 0 and m["success"] >= 0.99)
