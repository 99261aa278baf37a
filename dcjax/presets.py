"""The paper's learner settings (``shared/spec/algorithms.md``): the DQN configurations of both
problems, their networks' hidden layers and their exploration schedules.

The learner (:mod:`dcjax.dqn`) has no preset of its own; the experiments and the README's
examples build theirs from these.
"""

from __future__ import annotations

from typing import Any

from dcjax.dqn import DQNConfig, HParams


def crosswalk_config(total_samples: int, **overrides: Any) -> DQNConfig:
    """Crosswalk DQN: buffer 400k, target every 5000, batch 32, train_freq 4, start 10k,
    discount 0.99, PER 0.7 / 1e-3; every 20k samples an evaluation on 1000 episodes."""
    base = dict(
        total_samples=total_samples,
        buffer_size=400_000,
        target_update=5_000,
        batch_size=32,
        train_freq=4,
        train_start=10_000,
        discount=0.99,
        per_alpha=0.7,
        per_eps=1e-3,
        eval_every=20_000,
        eval_episodes=1000,
        eval_max_steps=100,
    )
    return DQNConfig(**{**base, **overrides})


def fisheries_config(total_samples: int, **overrides: Any) -> DQNConfig:
    """Fisheries DQN: buffer 500k, target every 2000, batch 32, train_freq 4, start 1k,
    discount 0.99, PER 0.7 / 1e-3; evaluation on 100 episodes of 100 seasons."""
    base = dict(
        total_samples=total_samples,
        buffer_size=500_000,
        target_update=2_000,
        batch_size=32,
        train_freq=4,
        train_start=1_000,
        discount=0.99,
        per_alpha=0.7,
        per_eps=1e-3,
        eval_every=min(total_samples, 10_000),
        eval_episodes=100,
        eval_max_steps=100,
    )
    return DQNConfig(**{**base, **overrides})


CROSSWALK_HIDDEN = {"dqn": (32, 32, 32, 32), "single": (32, 32), "correction": (32, 32)}
FISHERIES_HIDDEN = (16,)
FISHERIES_HPARAMS = HParams(lr=1e-4, exploration_fraction=0.2, eps_end=0.05)
# The paper's best crosswalk schedules (fraction / final epsilon); the single-pedestrian
# network's is the 0.5 / 0.01.
CROSSWALK_HPARAMS = {
    "dqn": HParams(lr=1e-4, exploration_fraction=0.5, eps_end=0.01),
    "single": HParams(lr=1e-4, exploration_fraction=0.5, eps_end=0.01),
    "maxmin_correction": HParams(lr=1e-4, exploration_fraction=0.0, eps_end=0.01),
    "maxsum_correction": HParams(lr=1e-4, exploration_fraction=0.2, eps_end=0.0),
}
