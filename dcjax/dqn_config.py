"""The learner's settings: :class:`DQNConfig` (what fixes shapes and loop counts, static) and
:class:`HParams` (what changes no shape, vmappable over a sweep's runs). Both refuse invalid
values when they are made or checked, naming the field, before anything compiles. The
learner itself: :mod:`dcjax.dqn`; the paper's values: :mod:`dcjax.presets`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

LOSS_NAMES = ("huber", "squared")  # dcjax.dqn.LOSSES: the TD losses by name


@dataclasses.dataclass(frozen=True)
class DQNConfig:
    """Everything that fixes shapes and loop counts (static). Counts are in samples."""

    total_samples: int
    num_envs: int = 16
    buffer_size: int = 400_000
    batch_size: int = 32
    train_freq: int = 4  # one update per train_freq samples
    train_start: int = 10_000
    target_update: int = 5_000  # copy the online network every this many samples
    discount: float = 0.99
    double: bool = True
    prioritized: bool = True
    per_alpha: float = 0.7
    per_eps: float = 1e-3
    per_beta: float = 0.4  # fixed importance-sampling exponent (weights / batch max)
    max_grad_norm: float = 10.0
    huber_delta: float = 1.0
    # "huber" (the paper's learner) or "squared" (0.5 td^2, as rejax's DQN). A huge huber_delta
    # is no substitute: optax.huber_loss's gradient vanishes there (delta 1e9: zero).
    loss: str = "huber"
    eps_start: float = 1.0
    eval_every: int = 20_000  # samples per chunk; a greedy evaluation ends each chunk
    eval_episodes: int = 1000
    eval_max_steps: int = 100
    # Also keep the parameters of the best evaluation so far (highest score, the latest among
    # ties) in ``TrainState.best``: the paper reports networks picked from frozen snapshots.
    keep_best: bool = False

    def __post_init__(self):
        validate_config(self)

    @property
    def num_chunks(self) -> int:
        return self.total_samples // self.eval_every

    @property
    def steps_per_chunk(self) -> int:
        return self.eval_every // self.num_envs

    @property
    def updates_per_step(self) -> int:
        """Gradient updates per vector step (when N >= train_freq)."""
        return max(1, self.num_envs // self.train_freq)

    @property
    def update_period(self) -> int:
        """Vector steps between updates (when N < train_freq)."""
        return max(1, self.train_freq // self.num_envs)


def _positive_int(cfg, name):
    value = getattr(cfg, name)
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"invalid {name}={value!r}: needs an int >= 1")


def validate_config(c: DQNConfig) -> None:
    """Raise a ValueError naming the field; called at construction, before any compilation."""
    for name in (
        "total_samples",
        "num_envs",
        "buffer_size",
        "batch_size",
        "train_freq",
        "target_update",
        "eval_every",
        "eval_episodes",
        "eval_max_steps",
    ):
        _positive_int(c, name)
    for name in ("double", "prioritized", "keep_best"):
        if not isinstance(getattr(c, name), bool):
            raise ValueError(f"invalid {name}={getattr(c, name)!r}: needs True or False")
    if not isinstance(c.train_start, int) or c.train_start < 0:
        raise ValueError(f"invalid train_start={c.train_start!r}: needs an int >= 0")
    if c.num_envs % c.train_freq and c.train_freq % c.num_envs:
        raise ValueError(
            f"invalid num_envs={c.num_envs}: one of num_envs and train_freq={c.train_freq} must "
            "divide the other, to keep one update per train_freq samples"
        )
    if c.eval_every % c.num_envs:
        raise ValueError(
            f"invalid eval_every={c.eval_every}: must be a multiple of num_envs={c.num_envs}"
        )
    if c.steps_per_chunk % c.update_period:
        raise ValueError(
            f"invalid eval_every={c.eval_every}: must be a multiple of train_freq={c.train_freq}"
        )
    if c.total_samples % c.eval_every:
        raise ValueError(
            f"invalid total_samples={c.total_samples}: must be a multiple of "
            f"eval_every={c.eval_every}"
        )
    if c.num_envs > c.buffer_size:
        raise ValueError(f"invalid buffer_size={c.buffer_size}: below num_envs={c.num_envs}")
    if not 0 < c.discount <= 1:
        raise ValueError(f"invalid discount={c.discount}: must lie in (0, 1]")
    for name in ("per_alpha", "per_beta", "eps_start"):
        if not 0 <= getattr(c, name) <= 1:
            raise ValueError(f"invalid {name}={getattr(c, name)}: must lie in [0, 1]")
    for name in ("per_eps", "huber_delta"):
        if not 0 < getattr(c, name) < float("inf"):
            raise ValueError(f"invalid {name}={getattr(c, name)}: must be finite and positive")
    # inf is the documented "no clipping" (a peer's setting, benchmarks/peers.py)
    if not c.max_grad_norm > 0:
        raise ValueError(f"invalid max_grad_norm={c.max_grad_norm}: must be positive (inf: none)")
    if c.loss not in LOSS_NAMES:
        raise ValueError(f"invalid loss={c.loss!r}: one of {sorted(LOSS_NAMES)}")


@struct.dataclass
class HParams:
    """Hyperparameters that change no shape: vmappable (``dcjax.sweep``)."""

    lr: float = 1e-4
    exploration_fraction: float = 0.5  # fraction of the run over which epsilon decays linearly
    eps_end: float = 0.01
    q: Any = None  # the Q-model's own hyperparameters (e.g. the correction weight)
    # The run length the schedule is a fraction of; 0 means the config's total_samples. Runs of
    # several budgets then share one compiled program (``sweep.run(..., num_chunks=...)``).
    schedule_samples: float = 0.0

    def check(self) -> None:
        """Raise a ValueError naming the field (concrete values only). NaN and inf are
        refused everywhere: a NaN compares false, so a bound alone would let it through."""
        for name, lo, hi in (
            ("lr", 0.0, None),
            ("exploration_fraction", 0.0, 1.0),
            ("eps_end", 0.0, 1.0),
            ("schedule_samples", 0.0, float("inf")),
        ):
            value = jnp.asarray(getattr(self, name))
            if isinstance(value, jax.core.Tracer):
                continue
            in_range = (value >= lo) & (value <= hi) if hi is not None else value > lo
            if not bool(jnp.all(jnp.isfinite(value) & in_range)):
                bound = f"finite, in [{lo}, {hi}]" if hi is not None else "finite and > 0"
                raise ValueError(f"invalid {name}={getattr(self, name)}: must be {bound}")
        for path, leaf in jax.tree_util.tree_flatten_with_path(self.q)[0]:
            value = jnp.asarray(leaf)
            if isinstance(value, jax.core.Tracer) or not jnp.issubdtype(value.dtype, jnp.inexact):
                continue
            if not bool(jnp.all(jnp.isfinite(value))):
                where = jax.tree_util.keystr(path)
                raise ValueError(f"invalid q{where}: non-finite values (NaN or inf)")
