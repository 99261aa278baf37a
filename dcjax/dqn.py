"""DQN as one pure, jitted program: ``make_train(config, env, qmodel, ...) -> Trainer``.

Double DQN targets, a dueling head (a property of the Q-model), prioritized replay with
importance weights, a target network, Huber loss, gradient-norm clipping, Adam, and a linear
epsilon schedule (shared/spec/algorithms.md). ``N = config.num_envs`` environments run in
parallel with auto-reset; one gradient update happens every ``train_freq`` *samples*, whatever N
is (N is a speed knob, not a hyperparameter).

The run is a sequence of chunks of ``eval_every`` samples. Each chunk is a ``lax.scan`` over
vector steps followed by a greedy evaluation of a frozen snapshot on the evaluation
configuration, so training curves come out of the run itself. ``Trainer.train(key, hparams)``
runs every chunk inside one jitted program; ``Trainer.init`` / ``Trainer.chunk`` are the same
computation split for progress bars, logging and checkpoints (bit-identical results).

Action values may be shaped ``(n_actions,)`` or ``(agents, n_actions)``: the greedy joint
action is the per-agent argmax, the TD error is per agent (with the reward broadcast or per
agent), and the loss averages over agents.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jax.flatten_util import ravel_pytree

from dcjax import replay
from dcjax.dqn_config import LOSS_NAMES, DQNConfig, HParams
from dcjax.evaluate import action_shape, rollout
from dcjax.networks import QModel, zero_params
from envs_jax.core import Environment
from envs_jax.wrappers import EpisodeStatistics

# --------------------------------------------------------------------------------------------
# The pieces, written for one example or one batch


def epsilon(samples: jax.Array, config: DQNConfig, hp: HParams) -> jax.Array:
    """Linear decay from eps_start to eps_end over exploration_fraction of the run (of
    ``hp.schedule_samples`` samples when positive, else of ``config.total_samples``)."""
    length = jnp.where(hp.schedule_samples > 0, hp.schedule_samples, config.total_samples)
    decay = jnp.maximum(hp.exploration_fraction * length, 1.0)
    frac = jnp.clip(samples / decay, 0.0, 1.0)
    return config.eps_start + frac * (hp.eps_end - config.eps_start)


def _expand_like(x: jax.Array, like: jax.Array) -> jax.Array:
    """Append singleton axes so a per-example value broadcasts against per-agent values."""
    return x.reshape(x.shape + (1,) * (like.ndim - x.ndim))


def select(q: jax.Array, action: jax.Array) -> jax.Array:
    """Q(s, a): ``q`` (..., n_actions), ``action`` (...) -> (...)."""
    return jnp.take_along_axis(q, action[..., None].astype(jnp.int32), axis=-1)[..., 0]


def td_target(
    reward, terminated, q_next_online, q_next_target, discount: float, double: bool, mix=None
) -> jax.Array:
    """``r + gamma (1 - terminated) Q_target(s', a*)``, a* = argmax of the online (double DQN)
    or target network. Shapes: q_next_* (B, *agents, A); reward (B,) or (B, *agents).

    ``mix`` (see ``QModel.mix``) combines the agents' next values, and per-agent rewards."""
    chooser = q_next_online if double else q_next_target
    best = jnp.argmax(chooser, axis=-1)
    q_next = select(q_next_target, best)
    if mix is not None:
        if reward.ndim == q_next.ndim:
            reward = mix(reward)
        q_next = mix(q_next)
    reward = _expand_like(reward, q_next)
    alive = _expand_like(1.0 - terminated.astype(jnp.float32), q_next)
    return reward + discount * alive * q_next


def huber(x: jax.Array, delta: float) -> jax.Array:
    return optax.huber_loss(x, delta=delta)


def squared(x: jax.Array, delta: float) -> jax.Array:
    del delta
    return 0.5 * jnp.square(x)


LOSSES = {"huber": huber, "squared": squared}
assert set(LOSSES) == set(LOSS_NAMES)


@struct.dataclass
class Snapshot:
    """The parameters of one evaluation with its score and sample count (-1: none yet)."""

    params: jax.Array  # flat, as TrainState.params
    score: jax.Array  # () float32, the evaluation's mean return
    samples: jax.Array  # () int32


@struct.dataclass
class TrainState:
    params: Any
    target_params: Any
    opt_state: Any
    buffer: replay.Buffer
    env_state: Any
    obs: jax.Array
    key: jax.Array
    samples: jax.Array  # () int32, environment samples so far
    updates: jax.Array  # () int32, gradient updates so far
    chunk: jax.Array  # () int32, chunks completed
    best: Snapshot | None = None  # with ``DQNConfig.keep_best`` only


@dataclasses.dataclass(frozen=True)
class Trainer:
    """The compiled-once pieces of one training run (see module docstring)."""

    config: DQNConfig
    init: Any  # (key, hparams) -> TrainState
    chunk: Any  # (state, hparams) -> (state, metrics)
    train: Any  # (key, hparams) -> (state, metrics stacked over chunks)
    greedy: Any  # (flat params, obs, hyper) -> action
    unravel: Any  # flat parameter vector (TrainState.params) -> the Q-model's parameter tree
    # The pieces inside a chunk, for the wiring tests:
    loss: Any  # (flat params, flat target params, batch, weights (B,), hyper) -> (loss, td)
    update: Any  # (state, hparams, key, active) -> (state, (loss, mean |td|)): one step
    evaluate: Any = None  # (key, flat params, hyper) -> the chunk's evaluation metrics
    # The training and evaluation environments with their parameters (``resume_record``).
    environment: tuple[str, str] = ("", "")


def make_train(
    config: DQNConfig,
    env: Environment,
    qmodel: QModel,
    env_params: Any,
    eval_params: Any = None,
    eval_env: Environment | None = None,
) -> Trainer:
    """Build the training program for ``qmodel`` on ``env`` (train / evaluation parameters).

    ``eval_env``: where the greedy evaluations run, if not ``env`` (e.g. the environment
    without a reward wrapper used for training, so scores keep their usual meaning).
    """
    eval_params = env_params if eval_params is None else eval_params
    eval_env = env if eval_env is None else eval_env
    stats_env = EpisodeStatistics(env)
    n = config.num_envs
    space = env.action_space(env_params)
    actions = action_shape(space)

    # The learner keeps the trainable parameters as one flat vector: Adam, clipping, target
    # copies and masking then run as a few wide operations instead of one per layer array
    # (that per-array overhead dominated small networks on the CPU: docs/performance.md).
    _, unravel = ravel_pytree(zero_params(qmodel))

    def apply_flat(flat, obs, hyper):
        return qmodel.apply(unravel(flat), obs, hyper)

    def q_batch(flat, obs, hyper):
        return jax.vmap(apply_flat, in_axes=(None, 0, None))(flat, obs, hyper)

    def greedy(flat, obs, hyper):
        return jnp.argmax(apply_flat(flat, obs, hyper), axis=-1).astype(jnp.int32)

    def optimizer(hp: HParams):
        return optax.chain(
            optax.clip_by_global_norm(config.max_grad_norm),
            optax.inject_hyperparams(optax.adam)(learning_rate=hp.lr),
        )

    def check_q_shape(flat, obs, hyper) -> None:
        """One value per action of the environment's action space, else a ValueError while
        tracing (before anything compiles): a Q-model with too few values would otherwise
        train silently on fewer actions, as exploration draws from the values' count."""
        got = tuple(jax.eval_shape(apply_flat, flat, obs, hyper).shape)
        want = (*actions, space.n)
        if got != want:
            raise ValueError(
                f"the Q-model gives action values of shape {got}; the action space {space} "
                f"needs {want}"
            )

    # -- initialisation ----------------------------------------------------------------------
    def init(key, hp: HParams) -> TrainState:
        key, k_params, k_env = jax.random.split(key, 3)
        params, _ = ravel_pytree(qmodel.init(k_params))
        obs, env_state = jax.vmap(stats_env.reset, in_axes=(0, None))(
            jax.random.split(k_env, n), env_params
        )
        check_q_shape(params, obs[0], hp.q)
        example = {
            "obs": obs[0],
            "action": jnp.zeros(actions, jnp.int32),
            "reward": jnp.zeros(_reward_example(env, env_params).shape, jnp.float32),
            "next_obs": obs[0],
            "terminated": jnp.float32(0.0),
        }
        return TrainState(
            params=params,
            target_params=params,
            opt_state=optimizer(hp).init(params),
            buffer=replay.init(example, config.buffer_size),
            env_state=env_state,
            obs=obs,
            key=key,
            samples=jnp.int32(0),
            updates=jnp.int32(0),
            chunk=jnp.int32(0),
            best=(
                Snapshot(params=params, score=jnp.float32(-jnp.inf), samples=jnp.int32(-1))
                if config.keep_best
                else None
            ),
        )

    # -- one gradient update -----------------------------------------------------------------
    def loss_fn(params, target_params, batch, weights, hyper):
        q = q_batch(params, batch["obs"], hyper)
        # The online network on s' in a pass of its own, outside the gradient: one pass over
        # s and s' together would carry zero cotangents for s' through the whole backward pass
        # (slower: docs/performance.md).
        q_next_online = None
        if config.double:
            q_next_online = q_batch(jax.lax.stop_gradient(params), batch["next_obs"], hyper)
        q_sa = qmodel.mix(select(q, batch["action"]))
        q_next_target = q_batch(target_params, batch["next_obs"], hyper)
        target = td_target(
            batch["reward"],
            batch["terminated"],
            q_next_online,
            q_next_target,
            config.discount,
            config.double,
            qmodel.mix,
        )
        td = q_sa - jax.lax.stop_gradient(target)
        td_loss = LOSSES[config.loss](td, config.huber_delta)
        per_example = jnp.mean(td_loss.reshape(td.shape[0], -1), axis=1)
        loss = jnp.mean(weights * per_example)
        if qmodel.penalty is not None:
            penalty = jax.vmap(qmodel.penalty, in_axes=(None, 0, None))
            loss = loss + jnp.mean(penalty(unravel(params), batch["obs"], hyper))
        return loss, td

    def update(state: TrainState, hp: HParams, key, active):
        """One gradient step; where ``active`` is False nothing changes.

        Masking instead of ``lax.cond``: a conditional over the state would copy the replay
        buffer; here only the parameters, the optimizer state and the 32 touched priorities
        are selected.
        """
        buffer = state.buffer
        if config.prioritized:
            index, batch, weights = replay.sample_prioritized(
                buffer, key, config.batch_size, config.per_beta
            )
        else:
            index, batch = replay.sample_uniform(buffer, key, config.batch_size)
            weights = jnp.ones((config.batch_size,), jnp.float32)
        (loss, td), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, state.target_params, batch, weights, hp.q
        )
        updates, opt_state = optimizer(hp).update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        td_abs = jnp.mean(jnp.abs(td).reshape(td.shape[0], -1), axis=1)
        if config.prioritized:
            buffer = replay.update_priorities(
                buffer, index, td_abs, config.per_alpha, config.per_eps, active
            )
        keep = lambda new, old: jnp.where(active, new, old)
        state = state.replace(
            params=jax.tree.map(keep, params, state.params),
            opt_state=jax.tree.map(keep, opt_state, state.opt_state),
            buffer=buffer,
            updates=state.updates + active.astype(jnp.int32),
        )
        return state, (jnp.where(active, loss, 0.0), jnp.where(active, jnp.mean(td_abs), 0.0))

    def learn(state: TrainState, hp: HParams, key, active):
        """``config.updates_per_step`` updates, in a loop rather than unrolled: unrolled, XLA
        fused each update's parameter arithmetic into the next update's consumers, which
        recomputed it (docs/performance.md). The stored transitions (286 MB for the crosswalk)
        are only read here, so they stay out of the loop's carry, which XLA may copy."""
        rows = state.buffer.rows
        placeholder = jnp.zeros((0,) + rows.shape[1:], rows.dtype)

        def body(i, carry):
            state, loss_sum, td_sum = carry
            state, (loss, td) = update(
                _with_rows(state, rows), hp, jax.random.fold_in(key, i), active
            )
            return _with_rows(state, placeholder), loss_sum + loss, td_sum + td

        zero = jnp.float32(0.0)
        state, loss_sum, td_sum = jax.lax.fori_loop(
            0, config.updates_per_step, body, (_with_rows(state, placeholder), zero, zero)
        )
        return _with_rows(state, rows), loss_sum, td_sum

    # -- one vector step: act, store, learn --------------------------------------------------
    def vector_step(carry, step_index):
        state, hp, sums = carry
        key, k_act, k_rand, k_explore, k_env, k_learn = jax.random.split(state.key, 6)
        eps = epsilon(state.samples, config, hp)
        q = q_batch(state.params, state.obs, hp.q)
        greedy_action = jnp.argmax(q, axis=-1).astype(jnp.int32)
        random_action = jax.random.randint(k_rand, greedy_action.shape, 0, q.shape[-1])
        explore = jax.random.uniform(k_explore, (n,)) < eps  # joint: all agents at once
        action = jnp.where(_expand_like(explore, greedy_action), random_action, greedy_action)
        obs, env_state, reward, terminated, truncated, info = jax.vmap(
            stats_env.step_autoreset, in_axes=(0, 0, 0, None)
        )(jax.random.split(k_env, n), state.env_state, action, env_params)
        transitions = {
            "obs": state.obs,
            "action": action,
            "reward": reward.astype(jnp.float32),
            "next_obs": info["final_obs"],  # the true next observation, even at a reset
            "terminated": terminated.astype(jnp.float32),  # truncations are bootstrapped
        }
        buffer = replay.add(
            state.buffer, transitions, config.per_alpha if config.prioritized else 1.0
        )
        samples = state.samples + n
        state = state.replace(buffer=buffer, env_state=env_state, obs=obs, key=key, samples=samples)

        due = (samples >= config.train_start) & ((step_index + 1) % config.update_period == 0)

        state, loss_sum, td_sum = learn(state, hp, k_learn, due)
        copy = (samples // config.target_update) > (state.samples - n) // config.target_update
        target = jax.tree.map(
            lambda new, old: jnp.where(copy, new, old), state.params, state.target_params
        )
        state = state.replace(target_params=target)
        done = info["episode_done"]
        sums = {
            "loss": sums["loss"] + loss_sum,
            "td_abs": sums["td_abs"] + td_sum,
            "updates": sums["updates"] + jnp.where(due, config.updates_per_step, 0),
            "episodes": sums["episodes"] + jnp.sum(done),
            "return": sums["return"] + jnp.sum(jnp.where(done, info["episode_return"], 0.0)),
        }
        return (state, hp, sums), None

    # -- greedy evaluation of a frozen snapshot ----------------------------------------------
    def greedy_policy(key, obs, theta):
        params, hyper = theta
        return greedy(params, obs, hyper)

    run_episode = rollout(eval_env, eval_params, greedy_policy, config.eval_max_steps)

    def evaluate(key, params, hyper) -> dict:
        keys = jax.random.split(key, config.eval_episodes)
        scores, lengths, flags = jax.vmap(run_episode, in_axes=(0, None))(keys, (params, hyper))
        out = {
            "score": jnp.mean(scores),
            "score_stderr": jnp.std(scores, ddof=1) / jnp.sqrt(config.eval_episodes),
            "length": jnp.mean(lengths),
        }
        for name, flag in flags.items():
            out[f"rate_{name}"] = jnp.mean(flag)
            count = jnp.sum(flag)
            # Mean episode length among episodes that ended with this flag (nan if none).
            out[f"length_{name}"] = jnp.where(
                count > 0, jnp.sum(jnp.where(flag, lengths, 0)) / jnp.maximum(count, 1), jnp.nan
            )
        return out

    # -- a chunk: eval_every samples, then an evaluation -------------------------------------
    def chunk(state: TrainState, hp: HParams):
        zero = jnp.float32(0.0)
        sums = {
            "loss": zero,
            "td_abs": zero,
            "updates": jnp.int32(0),
            "episodes": jnp.int32(0),
            "return": zero,
        }
        (state, _, sums), _ = jax.lax.scan(
            vector_step, (state, hp, sums), jnp.arange(config.steps_per_chunk)
        )
        key, k_eval = jax.random.split(state.key)
        state = state.replace(key=key, chunk=state.chunk + 1)
        updates = jnp.maximum(sums["updates"], 1)
        metrics = {
            "samples": state.samples,
            "epsilon": epsilon(state.samples, config, hp),
            "loss": sums["loss"] / updates,
            "td_abs": sums["td_abs"] / updates,
            "updates": sums["updates"],
            "train_episodes": sums["episodes"],
            "train_return": sums["return"] / jnp.maximum(sums["episodes"], 1),
            # 0 once training has diverged (sweep.run warns): with XLA's fast CPU min / max
            # (devices.use_cpu_cores) a NaN need not reach the loss.
            "params_finite": jnp.all(jnp.isfinite(state.params)).astype(jnp.float32),
            **{f"eval_{k}": v for k, v in evaluate(k_eval, state.params, hp.q).items()},
        }
        if config.keep_best:
            state = state.replace(best=keep_better(state.best, state, metrics["eval_score"]))
            metrics["best_score"] = state.best.score
            metrics["best_samples"] = state.best.samples
        return state, metrics

    def keep_better(best: Snapshot, state: TrainState, score) -> Snapshot:
        """The new snapshot where its score is at least the best one's (a NaN score never)."""
        better = score >= best.score
        return Snapshot(
            params=jnp.where(better, state.params, best.params),
            score=jnp.where(better, score, best.score),
            samples=jnp.where(better, state.samples, best.samples),
        )

    def train(key, hp: HParams):
        state = init(key, hp)
        return jax.lax.scan(lambda s, _: chunk(s, hp), state, None, length=config.num_chunks)

    return Trainer(
        config=config,
        init=init,
        chunk=chunk,
        train=train,
        greedy=greedy,
        unravel=unravel,
        loss=loss_fn,
        update=update,
        evaluate=evaluate,
        environment=(f"{env.describe()} {env_params!r}", f"{eval_env.describe()} {eval_params!r}"),
    )


def _with_rows(state: TrainState, rows: jax.Array) -> TrainState:
    """The state with ``rows`` as the replay buffer's stored transitions."""
    return state.replace(buffer=state.buffer.replace(rows=rows))


def _reward_example(env: Environment, params) -> jax.Array:
    """The shape of one step's reward, without running anything."""
    key = jax.random.key(0)

    def one_step():
        obs, state = env.reset(key, params)
        actions = jnp.zeros(action_shape(env.action_space(params)), jnp.int32)
        return env.step(key, state, actions, params)[2]

    return jax.eval_shape(one_step)
