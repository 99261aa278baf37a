"""Policy evaluation: turn any policy ``(key, obs) -> action`` into an estimate of its action
values ``Q^pi(s, a)``, a frozen low-fidelity value like any other.

The paper's multi-fidelity pitch ("if a controller already exists, a value function can be
estimated using the Monte Carlo evaluation algorithm"; "we could perform policy evaluation
given a rule-based controller") made concrete, two ways:

* :func:`make_policy_evaluation`: TD policy evaluation, fitted Q on the policy's next action
  (SARSA's target on the evaluated policy, not on the behaviour): vectorised rollouts of the
  policy with a little uniform exploration (so every action is tried from the states the
  policy visits), a replay of ``(s, a, r, s', a' ~ pi(s'), terminated)``, and Huber TD(0)
  updates of a Q-model towards ``r + gamma (1 - terminated) Q_target(s', a')``. Time-outs are
  bootstrapped, as in the learner.
* :func:`monte_carlo_q`: plain Monte Carlo returns of the policy from one state and each first
  action, a check on small cases.

The estimate is a Q-model's parameters; ``corrections.frozen_q`` or a closure over them makes
it a ``Q_lo``. Nothing here is a branch of the learner (``dcjax.dqn``): a correction of a
controller is a correction of whatever ``Q_lo`` this returns.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from dcjax import replay
from dcjax.networks import QModel
from envs_jax.core import Discrete, Environment

Policy = Callable[[jax.Array, jax.Array], jax.Array]  # (key, one observation) -> action ()


@dataclasses.dataclass(frozen=True)
class EvaluationConfig:
    """TD policy evaluation; counts are in samples (environment steps)."""

    total_samples: int
    num_envs: int = 16
    buffer_size: int = 100_000
    batch_size: int = 32
    train_freq: int = 4  # one update per train_freq samples (num_envs a multiple of it)
    train_start: int = 1_000
    target_update: int = 5_000
    discount: float = 0.99
    lr: float = 1e-4
    explore: float = 0.1  # behaviour: a uniformly random action with this probability
    max_grad_norm: float = 10.0
    huber_delta: float = 1.0
    # Keep the parameters every this many samples (0: only at the end). Nothing here depends
    # on the run's length (no schedule), so the snapshot at b samples is the run of b samples.
    snapshot_every: int = 0

    def __post_init__(self):
        for name in ("total_samples", "num_envs", "buffer_size", "batch_size", "train_freq"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"invalid {name}={value!r}: needs an int >= 1")
        for name in ("train_start", "target_update", "snapshot_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"invalid {name}={value!r}: needs an int >= 0")
        if self.num_envs % self.train_freq:
            raise ValueError(
                f"invalid num_envs={self.num_envs}: needs a multiple of train_freq="
                f"{self.train_freq}"
            )
        if self.total_samples % self.num_envs:
            raise ValueError(
                f"invalid total_samples={self.total_samples}: needs a multiple of num_envs="
                f"{self.num_envs}"
            )
        if self.total_samples % self.segment:
            raise ValueError(
                f"invalid snapshot_every={self.snapshot_every}: total_samples="
                f"{self.total_samples} needs to be a multiple of it"
            )
        if self.segment % self.num_envs:
            raise ValueError(
                f"invalid snapshot_every={self.snapshot_every}: needs a multiple of num_envs="
                f"{self.num_envs}"
            )
        for name in ("discount", "explore"):
            _check_number(self, name, lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
        for name in ("lr", "huber_delta"):
            _check_number(self, name, lambda v: 0.0 < v < math.inf, "finite and > 0")
        # inf: no clipping
        _check_number(self, "max_grad_norm", lambda v: v > 0.0, "> 0 (inf: no clipping)")

    @property
    def segment(self) -> int:
        """Samples between snapshots."""
        return self.snapshot_every or self.total_samples

    @property
    def num_snapshots(self) -> int:
        return self.total_samples // self.segment

    @property
    def snapshot_samples(self) -> list[int]:
        return [self.segment * (i + 1) for i in range(self.num_snapshots)]

    @property
    def updates_per_step(self) -> int:
        return self.num_envs // self.train_freq


def _check_number(config, name: str, ok, bound: str) -> None:
    value = getattr(config, name)
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if not (number and not math.isnan(value) and ok(value)):
        raise ValueError(f"invalid {name}={value!r}: must be {bound}")


@dataclasses.dataclass(frozen=True)
class PolicyEvaluation:
    """``run(key) -> (params, metrics)``: the Q-model's parameters (a tree, each leaf with a
    leading axis of ``config.num_snapshots``: the parameters at ``config.snapshot_samples``)
    and per segment the mean loss (``loss``, over the updates made) and the behaviour's mean
    reward per sample (``reward``). ``init(key) -> carry`` and ``segment(carry) -> (carry,
    (flat params, metrics))`` are the same computation split for a progress bar. All three are
    jittable and vmappable over keys (seeds)."""

    config: EvaluationConfig
    run: Callable[[jax.Array], tuple[Any, dict]]
    init: Callable[[jax.Array], Any]
    segment: Callable[[Any], tuple[Any, tuple[jax.Array, dict]]]
    unravel: Callable[[jax.Array], Any]


def make_policy_evaluation(
    config: EvaluationConfig,
    env: Environment,
    qmodel: QModel,
    env_params: Any,
    policy: Policy,
) -> PolicyEvaluation:
    """Build TD policy evaluation of ``policy`` on ``env`` for ``qmodel`` (one agent, a
    ``Discrete`` action space; ``qmodel.apply(params, obs, None) -> (n_actions,)``)."""
    space = env.action_space(env_params)
    if not isinstance(space, Discrete):
        raise ValueError(f"policy evaluation needs a Discrete action space, got {space}")
    n = config.num_envs
    params0 = qmodel.init(jax.random.key(0))
    _, unravel = ravel_pytree(params0)
    optimizer = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.lr))

    def q_batch(flat, obs):
        return jax.vmap(lambda o: qmodel.apply(unravel(flat), o, None))(obs)

    def behaviour(key, obs):
        """``policy``, with a uniformly random action with probability ``explore``."""
        k_pi, k_coin, k_rand = jax.random.split(key, 3)
        pi = jax.vmap(policy)(jax.random.split(k_pi, obs.shape[0]), obs).astype(jnp.int32)
        coin = jax.random.uniform(k_coin, pi.shape) < config.explore
        return jnp.where(coin, jax.random.randint(k_rand, pi.shape, 0, space.n), pi)

    def loss_fn(flat, target, batch):
        q_sa = jnp.take_along_axis(q_batch(flat, batch["obs"]), batch["action"][:, None], 1)[:, 0]
        q_next = jnp.take_along_axis(
            q_batch(target, batch["next_obs"]), batch["next_action"][:, None], 1
        )[:, 0]
        y = batch["reward"] + config.discount * (1.0 - batch["terminated"]) * q_next
        td = q_sa - jax.lax.stop_gradient(y)
        return jnp.mean(optax.huber_loss(td, delta=config.huber_delta))

    def update(carry, key):
        flat, target, opt_state, buffer = carry
        _, batch = replay.sample_uniform(buffer, key, config.batch_size)
        batch = {**batch, "action": batch["action"].astype(jnp.int32)}
        batch["next_action"] = batch["next_action"].astype(jnp.int32)
        loss, grads = jax.value_and_grad(loss_fn)(flat, target, batch)
        updates, opt_state = optimizer.update(grads, opt_state, flat)
        return (optax.apply_updates(flat, updates), target, opt_state, buffer), loss

    def step(carry, _):
        flat, target, opt_state, buffer, env_state, obs, samples, key = carry
        key, k_act, k_env, k_next, k_learn = jax.random.split(key, 5)
        action = behaviour(k_act, obs)
        next_obs, env_state, reward, terminated, _, info = jax.vmap(
            env.step_autoreset, in_axes=(0, 0, 0, None)
        )(jax.random.split(k_env, n), env_state, action, env_params)
        final = info["final_obs"]  # the true next observation, even at a reset
        # The evaluated policy's own next action (no exploration): the target is Q^pi's.
        next_action = jax.vmap(policy)(jax.random.split(k_next, n), final).astype(jnp.int32)
        buffer = replay.add(
            buffer,
            {
                "obs": obs,
                "action": action,
                "reward": reward.astype(jnp.float32),
                "next_obs": final,
                "next_action": next_action,
                "terminated": terminated.astype(jnp.float32),
            },
        )
        samples = samples + n
        active = samples >= config.train_start
        keys = jax.random.split(k_learn, config.updates_per_step)
        (new_flat, _, new_opt, _), losses = jax.lax.scan(
            update, (flat, target, opt_state, buffer), keys
        )
        keep = lambda new, old: jnp.where(active, new, old)
        flat = keep(new_flat, flat)
        opt_state = jax.tree.map(keep, new_opt, opt_state)
        if config.target_update > 0:
            copy = samples // config.target_update > (samples - n) // config.target_update
        else:
            copy = jnp.bool_(True)
        target = jnp.where(copy, flat, target)
        metrics = {
            "loss": jnp.where(active, jnp.sum(losses), 0.0),
            "updates": jnp.where(active, config.updates_per_step, 0),
            "reward": jnp.mean(reward),
        }
        return (flat, target, opt_state, buffer, env_state, next_obs, samples, key), metrics

    def segment(carry):
        carry, m = jax.lax.scan(step, carry, None, length=config.segment // n)
        metrics = {
            "loss": jnp.sum(m["loss"]) / jnp.maximum(jnp.sum(m["updates"]), 1),
            "reward": jnp.mean(m["reward"]),
        }
        return carry, (carry[0], metrics)

    def init(key):
        k_init, k_env, key = jax.random.split(key, 3)
        flat, _ = ravel_pytree(qmodel.init(k_init))
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(
            jax.random.split(k_env, n), env_params
        )
        example = {
            "obs": obs[0],
            "action": jnp.int32(0),
            "reward": jnp.float32(0.0),
            "next_obs": obs[0],
            "next_action": jnp.int32(0),
            "terminated": jnp.float32(0.0),
        }
        buffer = replay.init(example, config.buffer_size)
        return (flat, flat, optimizer.init(flat), buffer, env_state, obs, jnp.int32(0), key)

    def run(key):
        _, (flats, metrics) = jax.lax.scan(
            lambda c, _: segment(c), init(key), None, length=config.num_snapshots
        )
        return jax.vmap(unravel)(flats), metrics

    return PolicyEvaluation(config=config, run=run, init=init, segment=segment, unravel=unravel)


def monte_carlo_q(
    env: Environment,
    env_params: Any,
    policy: Policy,
    key: jax.Array,
    state: Any,
    obs: jax.Array,
    rollouts: int,
    horizon: int,
    discount: float,
) -> tuple[jax.Array, jax.Array]:
    """Monte Carlo ``Q^pi(s, a)`` for every action ``a`` from one environment state ``s``
    (``state``, observed as ``obs``):
    take ``a``, then follow ``policy`` until the episode ends or ``horizon`` steps in all;
    the discounted return averaged over ``rollouts`` episodes. Returns (means, standard
    errors), each ``(n_actions,)``. A time-out inside the horizon ends the return there (it is
    the environment's own end), so this is Q^pi of the finite-horizon problem."""
    space = env.action_space(env_params)
    if not isinstance(space, Discrete):
        raise ValueError(f"monte_carlo_q needs a Discrete action space, got {space}")
    if rollouts < 2 or horizon < 1:
        raise ValueError(f"needs rollouts >= 2 and horizon >= 1, got {rollouts}, {horizon}")

    def episode(key, first):
        def body(carry, inputs):
            t, k = inputs
            state, obs, alive, ret = carry
            k_pi, k_env = jax.random.split(k)
            action = jnp.where(t == 0, first, policy(k_pi, obs)).astype(jnp.int32)
            obs2, state2, reward, terminated, truncated, _ = env.step(
                k_env, state, action, env_params
            )
            ret = ret + jnp.where(alive, discount**t * reward, 0.0)
            alive = alive & ~(terminated | truncated)
            return (state2, obs2, alive, ret), None

        steps = (jnp.arange(horizon), jax.random.split(key, horizon))
        (_, _, _, ret), _ = jax.lax.scan(body, (state, obs, jnp.bool_(True), 0.0), steps)
        return ret

    keys = jax.random.split(key, (space.n, rollouts))
    returns = jax.vmap(lambda ks, a: jax.vmap(episode, in_axes=(0, None))(ks, a), in_axes=(0, 0))(
        keys, jnp.arange(space.n)
    )
    return jnp.mean(returns, axis=1), jnp.std(returns, axis=1, ddof=1) / jnp.sqrt(rollouts)
