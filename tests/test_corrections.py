"""Fusion, corrections and VDN: brute force on small cases, frozen parts, and the learner."""

from __future__ import annotations

import itertools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests_helpers import (
    N_ACTIONS,
    N_STATES,
    ChainParams,
    TabularMDP,
    optimal_q,
    small_config,
    table_qmodel,
)

from dcjax import corrections, dqn, fusion, sweep, vdn
from dcjax.networks import mlp_qmodel, per_agent_qmodel
from envs_jax import crosswalk as cw


def test_fusions_and_factorised_joint_argmax_against_brute_force():
    rng = np.random.default_rng(0)
    q_local = jnp.asarray(rng.normal(size=(5, 4)))
    np.testing.assert_allclose(np.asarray(fusion.fuse_sum(q_local)), np.asarray(q_local).sum(0))
    np.testing.assert_allclose(np.asarray(fusion.fuse_min(q_local)), np.asarray(q_local).min(0))
    custom = fusion.get(lambda q: jnp.max(q, axis=0))
    np.testing.assert_allclose(np.asarray(custom(q_local)), np.asarray(q_local).max(0))
    with pytest.raises(ValueError, match="fusion="):
        fusion.get("product")
    for n_agents in (1, 2, 3, 4):
        q = rng.normal(size=(n_agents, 4))
        joint = max(
            itertools.product(range(4), repeat=n_agents),
            key=lambda a: sum(q[i, a[i]] for i in range(n_agents)),
        )
        got = np.asarray(fusion.joint_argmax(jnp.asarray(q)))
        assert tuple(got.tolist()) == joint
        assert float(fusion.joint_value(jnp.asarray(q), jnp.asarray(got))) == pytest.approx(
            sum(q[i, joint[i]] for i in range(n_agents)), rel=1e-5
        )


@pytest.mark.slow
def test_decomposed_q_lo_fuses_the_single_network_over_slots():
    single = mlp_qmodel(jnp.zeros((4, 4)), 4, (8,))
    params = single.init(jax.random.key(0))
    q_single = corrections.frozen_q(single, params)
    hist = jax.random.normal(jax.random.key(1), (4, 22))
    subs = cw.decompose(hist)
    per_slot = np.stack([np.asarray(q_single(subs[i].reshape(4, 4))) for i in range(10)])
    q_sum = corrections.decomposed_q_lo(lambda x: q_single(x.reshape(4, 4)), cw.decompose, "sum")
    q_min = corrections.decomposed_q_lo(lambda x: q_single(x.reshape(4, 4)), cw.decompose, "min")
    np.testing.assert_allclose(np.asarray(q_sum(hist)), per_slot.sum(0), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(q_min(hist)), per_slot.min(0), rtol=1e-5)


@pytest.mark.slow
def test_the_correction_trains_delta_only():
    lo_net = mlp_qmodel(jnp.zeros(3), 2, (4,))
    lo_params = lo_net.init(jax.random.key(0))
    delta = mlp_qmodel(jnp.zeros(3), 2, (5,))
    q = corrections.corrected(corrections.frozen_q(lo_net, lo_params), delta, weight=0.1)
    params = q.init(jax.random.key(1))
    # Only the correction's parameters exist to be trained (and to get optimizer state).
    assert jax.tree.structure(params) == jax.tree.structure(delta.init(jax.random.key(1)))
    obs = jnp.array([0.3, -0.2, 0.5])
    expected = lo_net.apply(lo_params, obs) + 0.1 * delta.apply(params, obs)
    np.testing.assert_allclose(
        np.asarray(q.apply(params, obs, q.hyper)), np.asarray(expected), rtol=1e-6
    )

    # No gradient reaches Q_lo's parameters even when they are differentiated explicitly.
    def through_lo(lo_p):
        model = corrections.corrected(corrections.frozen_q(lo_net, lo_p), delta, 0.1)
        return jnp.sum(model.apply(params, obs, None))

    grads = jax.grad(through_lo)(lo_params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
    mult = corrections.corrected(
        corrections.frozen_q(lo_net, lo_params), delta, 0.5, form="multiplicative"
    )
    np.testing.assert_allclose(
        np.asarray(mult.apply(params, obs, None)),
        np.asarray(lo_net.apply(lo_params, obs) * (1 + 0.5 * delta.apply(params, obs))),
        rtol=1e-6,
    )
    with pytest.raises(ValueError, match="form="):
        corrections.corrected(corrections.zero_q_lo((2,)), delta, form="cubic")
    reg = corrections.corrected(corrections.zero_q_lo((2,)), delta, regularization=0.5)
    square = float(jnp.mean(delta.apply(params, obs) ** 2))
    assert float(reg.penalty(params, obs, None)) == pytest.approx(0.5 * square, rel=1e-6)
    # lambda is a hyperparameter like w: each run of a sweep scales the penalty by its own.
    assert reg.hyper == corrections.Hyper(w=1.0, lam=0.5)
    assert float(reg.penalty(params, obs, corrections.Hyper(lam=0.25))) == pytest.approx(
        0.25 * square, rel=1e-6
    )
    assert float(reg.penalty(params, obs, corrections.Hyper(lam=0.0))) == 0.0
    assert corrections.corrected(corrections.zero_q_lo((2,)), delta).penalty is None
    with pytest.raises(ValueError, match="regularization="):
        corrections.corrected(corrections.zero_q_lo((2,)), delta, regularization=float("nan"))


def test_switch_q_lo_picks_each_runs_prior_in_one_program():
    lo_net = mlp_qmodel(jnp.zeros(3), 2, (4,))
    lo_params = lo_net.init(jax.random.key(0))
    table = lambda obs, _: jnp.array([obs[0], -obs[1]])  # a prior without parameters
    priors = corrections.switch_q_lo(lambda obs, p: lo_net.apply(p, obs), table)
    delta = mlp_qmodel(jnp.zeros(3), 2, (5,))
    model = corrections.corrected(
        priors, delta, 0.5, lo_params=corrections.PriorChoice(0, lo_params)
    )
    params = model.init(jax.random.key(1))
    obs = jnp.array([0.3, -0.2, 0.5])
    d = delta.apply(params, obs)
    expected = [lo_net.apply(lo_params, obs) + 0.5 * d, jnp.array([0.3, 0.2]) + 0.5 * d]
    # The prior index is a hyperparameter: it survives sweep.stack as an integer, and the
    # vmapped runs of one program each use their own prior.
    hp = sweep.stack(
        [
            dqn.HParams(
                q=corrections.Hyper(0.5, lo=corrections.PriorChoice(jnp.int32(i), lo_params))
            )
            for i in (0, 1, 0)
        ]
    )
    assert hp.q.lo.prior.dtype == jnp.int32
    got = jax.jit(jax.vmap(lambda h: model.apply(params, obs, h)))(hp.q)
    for run, prior in enumerate((0, 1, 0)):
        np.testing.assert_allclose(np.asarray(got[run]), np.asarray(expected[prior]), rtol=1e-6)
    grads = jax.grad(
        lambda p: jnp.sum(
            model.apply(params, obs, corrections.Hyper(0.5, lo=corrections.PriorChoice(0, p)))
        )
    )(lo_params)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree.leaves(grads))
    with pytest.raises(ValueError, match="at least one"):
        corrections.switch_q_lo()


@pytest.mark.slow
def test_a_correction_on_a_perfect_q_lo_stays_near_zero_and_keeps_the_optimal_policy():
    q_star = jnp.asarray(optimal_q(), jnp.float32)
    model = corrections.corrected(lambda obs: obs @ q_star, table_qmodel(), weight=1.0)
    # A wide Huber zone: with the default (1) the loss's fixed point is a pseudo-median of the
    # TD targets, which sits ~0.1 below Q* on this MDP whose next-state values spread by +-1.
    # Uniform replay: prioritized replay's fixed importance exponent (0.4) biases the fixed
    # point itself (measured: a mean correction of ~0.08 over 12 seeds, against 0.02 uniform).
    # Seeds 0-9 at lr 1e-2 gave a largest |delta| of 0.071.
    cfg = small_config(total_samples=12_000, eval_every=6000, huber_delta=10.0, prioritized=False)
    trainer = dqn.make_train(cfg, TabularMDP(), model, ChainParams())
    hp = dqn.HParams(lr=1e-2, exploration_fraction=0.0, eps_end=1.0, q=corrections.Hyper(w=1.0))
    state, _ = jax.jit(trainer.train)(jax.random.key(0), hp)
    delta = np.asarray(state.params).reshape(N_STATES, N_ACTIONS)
    assert np.abs(delta).max() < 0.1  # TD noise only: the prior is already right
    np.testing.assert_array_equal(
        (np.asarray(q_star) + delta).argmax(1), np.asarray(q_star).argmax(1)
    )


@pytest.mark.slow
def test_a_correction_on_a_zero_q_lo_is_plain_dqn():
    env, params = TabularMDP(), ChainParams()
    cfg = small_config(total_samples=4000, eval_every=2000)
    hp = dqn.HParams(lr=3e-2, exploration_fraction=0.0, eps_end=1.0)
    plain = dqn.make_train(cfg, env, table_qmodel(), params)
    zero = corrections.corrected(corrections.zero_q_lo((N_ACTIONS,)), table_qmodel(), 1.0)
    corr = dqn.make_train(cfg, env, zero, params)
    s1, _ = jax.jit(plain.train)(jax.random.key(3), hp)
    s2, _ = jax.jit(corr.train)(jax.random.key(3), hp.replace(q=corrections.Hyper(w=1.0)))
    np.testing.assert_allclose(np.asarray(s1.params), np.asarray(s2.params), atol=1e-6)


@pytest.mark.slow
def test_per_agent_networks_and_vdn_shapes():
    obs = jnp.linspace(0.5, 1.5, 10)
    per_agent = per_agent_qmodel(obs, 10, 4, (16,))
    p = per_agent.init(jax.random.key(0))
    q = per_agent.apply(p, obs)
    assert q.shape == (10, 4)
    assert not np.allclose(np.asarray(q[0]), np.asarray(q[1]))  # separate initialisations
    boats = vdn.vdn_agents(jnp.zeros(1), lambda o: o[:, None], 4, (8,))
    pv = boats.init(jax.random.key(0))
    qv = boats.apply(pv, obs)
    assert qv.shape == (10, 4)
    np.testing.assert_allclose(np.asarray(boats.mix(qv[None, :, 0])), [float(jnp.mean(qv[:, 0]))])
    walkers = vdn.vdn_entities(jnp.zeros(16), cw.decompose, 4)
    pw = walkers.init(jax.random.key(0))
    hist = jax.random.normal(jax.random.key(2), (4, 22))
    q_walk = walkers.apply(pw, hist)
    assert q_walk.shape == (4,)
    # The mean of the shared network over the slots, not their sum.
    net = vdn.QNetwork(tuple(vdn.VDN_HIDDEN), 4, dueling=False)
    per_slot = np.stack([np.asarray(net.apply(pw, x)) for x in cw.decompose(hist)])
    np.testing.assert_allclose(np.asarray(q_walk), per_slot.mean(0), rtol=1e-5)


def test_vdn_with_shared_columns_is_the_per_slot_mean():
    """The factored VDN (the ego's first-layer product once, the output layer on the mean) is
    the per-slot network averaged: the same parameters, values and gradients up to rounding;
    the crosswalk's VDN is the factored one, on the ego's columns."""
    from experiments import crosswalk_methods as cm

    per_slot = vdn.vdn_entities(jnp.zeros(16), cw.decompose, 4)
    factored = vdn.vdn_entities(jnp.zeros(16), cw.decompose, 4, shared_columns=cw.ego_columns(4))
    params = per_slot.init(jax.random.key(0))
    chex.assert_trees_all_equal(params, factored.init(jax.random.key(0)))
    hist = jax.random.normal(jax.random.key(5), (8, 4, 22))
    for model in (factored, cm.model("vdn")[0]):
        q = jax.vmap(lambda h, m=model: m.apply(params, h))(hist)
        q_ref = jax.vmap(lambda h: per_slot.apply(params, h))(hist)
        np.testing.assert_allclose(np.asarray(q), np.asarray(q_ref), rtol=1e-5, atol=1e-6)

    def loss(model):
        return jax.grad(lambda p: jnp.sum(jax.vmap(lambda h: model.apply(p, h))(hist) ** 2))

    chex.assert_trees_all_close(loss(factored)(params), loss(per_slot)(params), atol=1e-5)
    # the ego's columns really are shared: any other choice is another function
    wrong = vdn.vdn_entities(jnp.zeros(16), cw.decompose, 4, shared_columns=(2, 3))
    assert not np.allclose(np.asarray(wrong.apply(params, hist[0])), np.asarray(q_ref[0]))
    with pytest.raises(ValueError, match="outside a sub-observation"):
        vdn.vdn_entities(jnp.zeros(16), cw.decompose, 4, shared_columns=(16,))


def test_the_crosswalk_fusions_are_the_ones_named():
    """max-sum adds the single network's values over the slots, max-min takes their minimum."""
    from experiments import crosswalk_methods as cm

    single, _ = cm.single_model()
    lo = single.init(jax.random.key(0))
    hist = jax.random.normal(jax.random.key(3), (4, 22))
    per_slot = np.stack([np.asarray(single.apply(lo, x, None)) for x in cw.decompose(hist)])
    for method, reduce in (("maxsum", np.sum), ("maxmin", np.min)):
        value = cm.q_lo(cm.FUSIONS[method])(hist, lo)
        np.testing.assert_allclose(np.asarray(value), reduce(per_slot, axis=0), rtol=1e-5)


@pytest.mark.slow
def test_global_reward_shares_the_team_reward():
    from envs_jax.fisheries import Fisheries, multi_boat
    from envs_jax.wrappers import GlobalReward

    env, params = Fisheries(), multi_boat(n_boats=3)
    obs, state = env.reset(jax.random.key(0), params)
    action = jnp.array([0, 1, 3])
    wrapped = {reduce: GlobalReward(env, reduce) for reduce in ("sum", "mean")}

    @jax.jit  # one program: eager dispatch of the samplers' primitives is slow
    def steps(state):
        plain = env.step(jax.random.key(1), state, action, params)[2]
        shared = {k: w.step(jax.random.key(1), state, action, params) for k, w in wrapped.items()}
        return plain, {k: (s[2], s[5]["individual_reward"]) for k, s in shared.items()}

    r, shared = steps(state)
    for reduce, expected in (("sum", jnp.sum(r)), ("mean", jnp.mean(r))):
        reward, individual = shared[reduce]
        np.testing.assert_allclose(np.asarray(reward), float(expected), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(individual), np.asarray(r))
    with pytest.raises(ValueError, match="reduce="):
        GlobalReward(env, "max")
