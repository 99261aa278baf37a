"""The learner's wiring against NumPy written here from the spec: the double-DQN target with
terminations, the importance weights and the regulariser in the loss, VDN's team value and the
per-agent priorities, clipped Adam, the target network's copies and the boats' joint
exploration. The networks' values come from the Q-models; everything the learner does with
them is recomputed by hand."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct
from jax.flatten_util import ravel_pytree
from tests_helpers import (
    N_ACTIONS,
    N_STATES,
    ChainParams,
    TabularMDP,
    small_config,
    table_qmodel,
)

from dcjax import corrections, dqn, replay, vdn
from dcjax.networks import QModel, mlp_qmodel, per_agent_qmodel
from envs_jax.core import Box, Environment, MultiDiscrete

K, A = 3, 4  # the agents of the multi-agent MDP, and each one's actions
_rng = np.random.default_rng(7)
P_K = _rng.dirichlet(np.ones(N_STATES), size=(N_STATES, A))
R_K = _rng.uniform(0.0, 1.0, size=(N_STATES, A))
Q_LO = _rng.uniform(0.0, 1.0, size=(N_STATES, N_ACTIONS))  # a fixed prior for the regulariser


@struct.dataclass
class AgentsParams:
    horizon: int = 20
    per_agent_reward: bool = struct.field(pytree_node=False, default=False)


class AgentsMDP(Environment):
    """K agents on one one-hot state; agent 0's action moves it; each agent earns R_K[s, a_i],
    summed (the global reward of decomposed DQN) or per agent (VDN's rewards)."""

    def reset(self, key, params):
        s = jax.random.randint(key, (), 0, N_STATES)
        return jax.nn.one_hot(s, N_STATES), (s, jnp.int32(0))

    def step(self, key, state, action, params):
        s, t = state
        s2 = jax.random.choice(key, N_STATES, p=jnp.asarray(P_K, jnp.float32)[s, action[0]])
        r = jnp.asarray(R_K, jnp.float32)[s, action]
        reward = r if params.per_agent_reward else jnp.sum(r)
        t = t + 1
        return (
            jax.nn.one_hot(s2, N_STATES),
            (s2, t),
            reward,
            jnp.bool_(False),
            t >= params.horizon,
            {},
        )

    def observation_space(self, params):
        return Box(0.0, 1.0, (N_STATES,))

    def action_space(self, params):
        return MultiDiscrete(K, A)


def agents_table() -> QModel:
    """One random Q-table per agent of the multi-agent MDP: (K, A) values."""
    return QModel(
        init=lambda key: {"table": jax.random.normal(key, (K, N_STATES, A))},
        apply=lambda p, obs, hyper=None: jnp.einsum("s,ksa->ka", obs, p["table"]),
    )


def np_huber(x, delta):
    a = np.abs(x)
    return np.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def batch_of(b, rng, agents=None, reward_shape=()):
    s, s2 = rng.integers(0, N_STATES, b), rng.integers(0, N_STATES, b)
    n_a = A if agents else N_ACTIONS
    return {
        "obs": jnp.asarray(np.eye(N_STATES)[s], jnp.float32),
        "action": jnp.asarray(rng.integers(0, n_a, (b, agents) if agents else b), jnp.int32),
        "reward": jnp.asarray(rng.uniform(-1, 1, (b, *reward_shape)), jnp.float32),
        "next_obs": jnp.asarray(np.eye(N_STATES)[s2], jnp.float32),
        "terminated": jnp.asarray(np.arange(b) % 3 == 0, jnp.float32),  # every third ends
    }


def q_values(trainer, model, flat, obs, hyper=None):
    tree = trainer.unravel(flat)
    return np.asarray(jax.vmap(lambda o: model.apply(tree, o, hyper))(obs), np.float64)


def reference_td(trainer, model, flat, target_flat, batch, gamma, mix=None, hyper=None):
    """The spec's double-DQN TD error, (B,) or (B, agents): the online network picks a* on s',
    the target network values it, a termination stops the bootstrap."""
    q = q_values(trainer, model, flat, batch["obs"], hyper)
    q_next_online = q_values(trainer, model, flat, batch["next_obs"], hyper)
    q_next_target = q_values(trainer, model, target_flat, batch["next_obs"], hyper)
    action = np.asarray(batch["action"])
    q_sa = np.take_along_axis(q, action[..., None], -1)[..., 0]
    best = q_next_online.argmax(-1)
    q_next = np.take_along_axis(q_next_target, best[..., None], -1)[..., 0]
    reward = np.asarray(batch["reward"], np.float64)
    if mix is not None:
        q_sa, q_next = mix(q_sa), mix(q_next)
        reward = mix(reward) if reward.ndim == 2 else reward
    alive = 1.0 - np.asarray(batch["terminated"])
    alive = alive.reshape(alive.shape + (1,) * (q_next.ndim - 1))
    reward = reward.reshape(reward.shape + (1,) * (q_next.ndim - reward.ndim))
    return q_sa - (reward + gamma * alive * q_next), best


def weighted_loss(td, weights, delta):
    per_example = np_huber(td, delta).reshape(td.shape[0], -1).mean(1)
    return float(np.mean(np.asarray(weights) * per_example))


def two_param_sets(model, seed=0):
    flat, _ = ravel_pytree(model.init(jax.random.key(seed)))
    target, _ = ravel_pytree(model.init(jax.random.key(seed + 1)))
    return flat, target


# --------------------------------------------------------------------------------------------
# The loss


def test_the_loss_is_the_importance_weighted_huber_of_the_double_dqn_td_error():
    model = table_qmodel(random=True)
    cfg = small_config(huber_delta=0.5)
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    flat, target = two_param_sets(model)
    rng = np.random.default_rng(1)
    batch = batch_of(12, rng)
    weights = jnp.asarray(rng.uniform(0.1, 1.0, 12), jnp.float32)
    td, best = reference_td(trainer, model, flat, target, batch, cfg.discount)
    # The cases that tell the pieces apart are in the batch: the online and the target
    # network pick different a* somewhere, TD errors fall on both sides of the Huber zone.
    by_target = q_values(trainer, model, target, batch["next_obs"]).argmax(-1)
    assert (best != by_target).any()
    assert (np.abs(td) > cfg.huber_delta).any() and (np.abs(td) < cfg.huber_delta).any()
    loss, got_td = trainer.loss(flat, target, batch, weights, None)
    np.testing.assert_allclose(np.asarray(got_td), td, rtol=1e-5, atol=1e-6)
    assert float(loss) == pytest.approx(weighted_loss(td, weights, cfg.huber_delta), rel=1e-5)
    # Without the weights the loss would be another number (what the test would miss).
    assert abs(weighted_loss(td, np.ones(12), cfg.huber_delta) - float(loss)) > 1e-2


def test_the_regulariser_is_added_to_the_loss_with_each_runs_lambda():
    q_lo = lambda obs: obs @ jnp.asarray(Q_LO, jnp.float32)
    delta = table_qmodel(random=True)
    model = corrections.corrected(q_lo, delta, weight=1.0, regularization=0.3)
    cfg = small_config()
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    flat, target = two_param_sets(model)
    rng = np.random.default_rng(2)
    batch = batch_of(10, rng)
    weights = jnp.ones(10, jnp.float32)
    table = np.asarray(trainer.unravel(flat)["table"], np.float64)
    square = np.mean(table[np.asarray(batch["obs"]).argmax(1)] ** 2)  # mean over batch, actions
    for lam in (0.3, 0.05):
        hyper = corrections.Hyper(w=1.0, lam=lam)
        td, _ = reference_td(trainer, model, flat, target, batch, cfg.discount, hyper=hyper)
        loss, _ = trainer.loss(flat, target, batch, weights, hyper)
        want = weighted_loss(td, weights, cfg.huber_delta) + lam * square
        assert float(loss) == pytest.approx(want, rel=1e-5)
        assert lam * square > 1e-2  # large enough to be missed


@pytest.mark.slow
def test_vdn_measures_the_td_error_on_the_team_mean_with_the_mean_reward():
    env, params = AgentsMDP(), AgentsParams(per_agent_reward=True)
    model = vdn.vdn_agents(
        jnp.zeros(N_STATES),
        lambda obs: jnp.tile(obs, (K, 1)) * (1.0 + jnp.arange(K))[:, None],
        A,
        (8,),
    )
    cfg = small_config()
    trainer = dqn.make_train(cfg, env, model, params)
    flat, target = two_param_sets(model)
    rng = np.random.default_rng(3)
    batch = batch_of(9, rng, agents=K, reward_shape=(K,))
    weights = jnp.ones(9, jnp.float32)
    mean = lambda x: x.mean(axis=1)
    td, _ = reference_td(trainer, model, flat, target, batch, cfg.discount, mix=mean)
    loss, got_td = trainer.loss(flat, target, batch, weights, None)
    assert got_td.shape == (9,)  # one error for the team
    np.testing.assert_allclose(np.asarray(got_td), td, rtol=1e-5, atol=1e-6)
    assert float(loss) == pytest.approx(weighted_loss(td, weights, cfg.huber_delta), rel=1e-5)
    # The sum over agents (a wrong mixer) is a different error.
    summed, _ = reference_td(
        trainer, model, flat, target, batch, cfg.discount, mix=lambda x: x.sum(1)
    )
    assert np.abs(summed - td).max() > 1e-2


@pytest.mark.slow
def test_decomposed_dqn_has_one_td_error_per_agent_and_priorities_from_their_mean():
    env, params = AgentsMDP(), AgentsParams()
    model = per_agent_qmodel(jnp.zeros(N_STATES), K, A, (8,))
    cfg = small_config(buffer_size=64, batch_size=16, per_alpha=0.6, per_eps=1e-3)
    trainer = dqn.make_train(cfg, env, model, params)
    hp = dqn.HParams(lr=1e-3)
    state = trainer.init(jax.random.key(0), hp)
    rng = np.random.default_rng(4)
    stored = batch_of(40, rng, agents=K)
    buffer = replay.add(state.buffer, stored, cfg.per_alpha)
    state = state.replace(buffer=buffer, target_params=two_param_sets(model, 5)[1])
    key = jax.random.key(9)
    index, batch, weights = replay.sample_prioritized(buffer, key, cfg.batch_size, cfg.per_beta)
    td, _ = reference_td(trainer, model, state.params, state.target_params, batch, cfg.discount)
    assert td.shape == (cfg.batch_size, K)
    new, (loss, td_mean) = trainer.update(state, hp, key, jnp.bool_(True))
    assert float(loss) == pytest.approx(weighted_loss(td, weights, cfg.huber_delta), rel=1e-5)
    td_abs = np.abs(td).mean(1)  # each transition's priority: its agents' mean |TD|
    assert float(td_mean) == pytest.approx(td_abs.mean(), rel=1e-5)
    leaves = np.asarray(new.buffer.leaves).reshape(-1)
    for i in np.unique(np.asarray(index)):
        drawn = (td_abs[np.asarray(index) == i] + cfg.per_eps) ** cfg.per_alpha
        assert np.isclose(leaves[i], drawn, rtol=1e-5).any()  # a repeat keeps one of its own
    untouched = np.setdiff1d(np.arange(40), np.asarray(index))
    np.testing.assert_allclose(leaves[untouched], 1.0)  # new transitions: max priority 1
    assert float(new.buffer.max_priority) == pytest.approx(
        max(1.0, td_abs.max() + cfg.per_eps), rel=1e-5
    )


# --------------------------------------------------------------------------------------------
# The update: clipped Adam on the weighted loss's gradient


def np_adam(grads, lr, b1=0.9, b2=0.999, eps=1e-8):
    """optax.adam's updates for a sequence of gradients (written out: bias-corrected moments)."""
    m = v = 0.0
    steps = []
    for t, g in enumerate(grads, start=1):
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        steps.append(-lr * (m / (1 - b1**t)) / (np.sqrt(v / (1 - b2**t)) + eps))
    return steps


@pytest.mark.slow
def test_an_update_is_adam_on_the_clipped_gradient_of_the_weighted_loss():
    model = mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (6,))
    clip = 0.05
    cfg = small_config(buffer_size=64, batch_size=16, max_grad_norm=clip)
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    hp = dqn.HParams(lr=1e-2)
    state = trainer.init(jax.random.key(0), hp)
    rng = np.random.default_rng(5)
    buffer = replay.add(state.buffer, batch_of(48, rng), cfg.per_alpha)
    state = state.replace(buffer=buffer, target_params=two_param_sets(model, 3)[1])
    params = [np.asarray(state.params, np.float64)]
    raw, clipped = [], []
    grad = jax.grad(lambda p, target, batch, w: trainer.loss(p, target, batch, w, None)[0])
    for step in range(3):
        key = jax.random.key(100 + step)
        _, batch, weights = replay.sample_prioritized(
            state.buffer, key, cfg.batch_size, cfg.per_beta
        )
        g = np.asarray(grad(state.params, state.target_params, batch, weights), np.float64)
        raw.append(g)
        clipped.append(g * min(1.0, clip / np.linalg.norm(g)))
        state, _ = trainer.update(state, hp, key, jnp.bool_(True))
        params.append(np.asarray(state.params, np.float64))
    norms = [np.linalg.norm(g) for g in raw]
    assert min(norms) > 2 * clip and max(norms) / min(norms) > 1.2  # clipping binds, unevenly
    want = params[0] + np.cumsum(np.stack(np_adam(clipped, hp.lr)), axis=0)
    np.testing.assert_allclose(np.stack(params[1:]), want, atol=2e-6)
    unclipped = params[0] + np.cumsum(np.stack(np_adam(raw, hp.lr)), axis=0)
    assert np.abs(unclipped - want).max() > 1e-4  # what the test would miss without clipping
    # Inactive: nothing moves.
    same, (loss, _) = trainer.update(state, hp, jax.random.key(1), jnp.bool_(False))
    np.testing.assert_array_equal(np.asarray(same.params), np.asarray(state.params))
    assert float(loss) == 0.0 and int(same.updates) == int(state.updates)


def test_the_learning_rate_reaches_adam():
    model = mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (6,))
    cfg = small_config(buffer_size=64, batch_size=16)
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    moves = []
    for lr in (1e-3, 4e-3):
        state = trainer.init(jax.random.key(0), dqn.HParams(lr=lr))
        state = state.replace(
            buffer=replay.add(state.buffer, batch_of(48, np.random.default_rng(6)), cfg.per_alpha)
        )
        new, _ = trainer.update(state, dqn.HParams(lr=lr), jax.random.key(2), jnp.bool_(True))
        moves.append(np.abs(np.asarray(new.params) - np.asarray(state.params)).max())
    # Adam's first step moves each parameter by lr (sign of its gradient) at most.
    assert moves[0] == pytest.approx(1e-3, rel=1e-3) and moves[1] == pytest.approx(4e-3, rel=1e-3)


# --------------------------------------------------------------------------------------------
# Inside a chunk: the target network's copies and joint exploration


@pytest.mark.slow
def test_the_target_network_is_copied_after_the_update_when_samples_cross_a_multiple():
    model = mlp_qmodel(jnp.zeros(N_STATES), N_ACTIONS, (6,))
    # 8 environments, a copy every 64 samples, chunks of 32: copies at the end of chunks 2, 4.
    cfg = small_config(
        total_samples=160,
        eval_every=32,
        target_update=64,
        train_start=8,
        train_freq=8,
        eval_episodes=2,
        buffer_size=256,
    )
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    hp = dqn.HParams(lr=1e-2)
    chunk = jax.jit(trainer.chunk)
    state = trainer.init(jax.random.key(0), hp)
    initial = np.asarray(state.params)
    history = []
    for _ in range(5):
        state, _ = chunk(state, hp)
        history.append((np.asarray(state.params), np.asarray(state.target_params)))
    (p1, t1), (p2, t2), (p3, t3), (p4, t4), (p5, t5) = history
    assert not np.array_equal(p1, initial)  # it learns from the first chunk on
    np.testing.assert_array_equal(t1, initial)
    np.testing.assert_array_equal(t2, p2)  # copied at sample 64, after that step's update
    np.testing.assert_array_equal(t3, p2)
    assert not np.array_equal(t3, p3)
    np.testing.assert_array_equal(t4, p4)
    np.testing.assert_array_equal(t5, p4)


@pytest.mark.slow
def test_the_boats_explore_jointly():
    """With probability epsilon every agent acts at random at once, not each on its own."""
    env, params = AgentsMDP(), AgentsParams()
    model = agents_table()
    eps, n = 0.5, 16
    # Learning never starts: the greedy actions stay those of the initial table.
    cfg = small_config(
        total_samples=2048,
        num_envs=n,
        eval_every=2048,
        train_start=10**6,
        buffer_size=2048,
        eval_episodes=2,
    )
    trainer = dqn.make_train(cfg, env, model, params)
    hp = dqn.HParams(exploration_fraction=0.0, eps_end=eps)  # epsilon = eps after step one
    state, _ = jax.jit(trainer.chunk)(trainer.init(jax.random.key(0), hp), hp)
    rows = state.buffer.layout.unflatten(state.buffer.rows)
    obs, action = np.asarray(rows["obs"])[n:], np.asarray(rows["action"])[n:]
    table = np.asarray(trainer.unravel(state.params)["table"])
    greedy = np.einsum("bs,ksa->bka", obs, table).argmax(-1)
    all_greedy = (action == greedy).all(1).mean()
    joint = (1 - eps) + eps * A**-K  # 0.508; each agent on its own: (1 - 3 eps / 4)^K = 0.24
    se = np.sqrt(joint * (1 - joint) / len(action))
    assert abs(all_greedy - joint) < 4 * se, (all_greedy, joint, se)
    # The random actions are uniform over each agent's actions.
    off = action[~(action == greedy).all(1)]
    counts = np.bincount(off.reshape(-1), minlength=A) / off.size
    np.testing.assert_allclose(counts, 1 / A, atol=0.05)
