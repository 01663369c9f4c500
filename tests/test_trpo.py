"""TRPO: conjugate gradient, Fisher-vector products, line search, the trust region, probes, vmap.

Each training run is compiled once per module (fixtures) and shared, at XLA's
lowest backend optimisation level (the probes' programs are tiny; compiling,
not running, dominates a CPU test run).
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import probes
from jaxfrenet.agents import networks, trpo
from jaxfrenet.agents.onpolicy import actor_critic

GAMMA = 0.9
FAST = {"xla_backend_optimization_level": 0}
# 32 envs x 8 steps, 60 updates; tiny separate MLPs.  A wider trust region than
# the default 0.01 so that 60 steps can move a policy all the way, and a larger
# value step so the value function keeps up.
CFG = trpo.TRPOConfig(
    total_timesteps=32 * 8 * 60, num_envs=32, num_steps=8, gamma=GAMMA, max_kl=0.05,
    vf_lr=1e-2, reward_scale=1.0, network="mlp", mlp_hidden=(16, 16))


def _compile(config, env, vmapped=False):
    train = trpo.make_train(config, env, None)
    if vmapped:
        return jax.jit(jax.vmap(train)).lower(jax.random.split(jax.random.key(0), 2)).compile(FAST)
    return jax.jit(train).lower(jax.random.key(0)).compile(FAST)


def _trained(env, config=CFG, seed=0):
    train = _compile(config, env)
    runner_state, metrics = train(jax.random.key(seed))
    return train, runner_state, jax.device_get(metrics)


def _policy_value(runner_state, config, env, obs):
    """``(mean [n, A], std [A], value [n])`` of the trained network at ``obs``."""
    obs = jnp.asarray(obs, jnp.float32).reshape((-1,) + tuple(env.observation_shape))
    mean, log_std, value = actor_critic(config, env).apply(runner_state.params, obs)
    return np.asarray(mean), np.exp(np.asarray(log_std)), np.asarray(value)


def _run(probe, config=CFG):
    env = probe()
    return (env,) + _trained(env, config)


@pytest.fixture(scope="module")
def target():
    return _run(probes.Target)


# ----------------------------------------------------------------------------- pieces
def test_conjugate_gradient_solves_an_spd_system():
    rng = np.random.default_rng(0)
    n = 12
    m = rng.normal(size=(n, n))
    a = m @ m.T + 0.5 * np.eye(n)                        # SPD, condition number ~ 100
    b = rng.normal(size=n)
    cg = jax.jit(lambda b: trpo.conjugate_gradient(lambda v: jnp.asarray(a, jnp.float32) @ v, b,
                                                   iters=3 * n, residual_tol=1e-10))
    x, residual = cg(jnp.asarray(b, jnp.float32))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-3, atol=1e-3)
    assert np.isfinite(float(residual)) and float(residual) < 1e-6
    # Ten iterations (TRPO's default) on a well-conditioned system are already close.
    x10, _ = trpo.conjugate_gradient(lambda v: (jnp.eye(n) * 2.0 + 0.1 * jnp.asarray(m @ m.T / n,
                                                                                       jnp.float32)) @ v,
                                     jnp.asarray(b, jnp.float32), iters=10)
    np.testing.assert_allclose(np.asarray(x10), np.linalg.solve(2.0 * np.eye(n) + 0.1 * m @ m.T / n, b),
                               rtol=1e-3, atol=1e-3)


def test_conjugate_gradient_stops_cleanly_once_solved():
    """Identity: solved after one iteration; the remaining ones must not divide 0 by 0."""
    b = jnp.arange(1.0, 5.0)
    x, residual = trpo.conjugate_gradient(lambda v: v, b, iters=10)
    np.testing.assert_allclose(np.asarray(x), np.asarray(b), rtol=1e-6)
    assert float(residual) == 0.0


def test_fisher_vector_product_is_the_kl_hessian():
    """J^T M J at the old policy equals the Hessian of the mean KL(pi_old || pi) (jvp of grad)."""
    net = networks.ActorCritic(2, networks.EncoderSpec("mlp", 1, hidden=(8, 8), activation="tanh"),
                               log_std_init=-0.3)
    obs = jax.random.normal(jax.random.key(0), (32, 3))
    params = net.init(jax.random.key(1), obs)
    policy, value = trpo._split(params)
    flat0, unravel = ravel_pytree(policy)

    def dist_params(flat):
        mean, log_std, _ = net.apply(trpo._merge(unravel(flat), value), obs)
        return mean, log_std

    @jax.jit
    def both(v):
        old = networks.gaussian(*dist_params(flat0))
        kl = lambda flat: old.kl_divergence(networks.gaussian(*dist_params(flat))).mean()
        hvp = jax.jvp(jax.grad(kl), (flat0,), (v,))[1]
        return trpo.gaussian_fisher_vector_product(dist_params, flat0, damping=0.1)(v), hvp + 0.1 * v

    fvp, expected = both(jax.random.normal(jax.random.key(2), flat0.shape))
    np.testing.assert_allclose(np.asarray(fvp), np.asarray(expected), rtol=1e-4, atol=1e-5)


def test_line_search_backtracks_until_kl_and_improvement_hold():
    # f(x) = x (to maximise), kl(x) = x^2: the full step 1.0 breaks kl <= 0.1; halving
    # gives 0.5 (kl 0.25, no), 0.25 (kl 0.0625, yes) on the third try.
    f = lambda x: (x.sum(), ((x ** 2).sum(), None))
    x, accepted, tries, surr, kl = trpo.backtracking_line_search(f, jnp.zeros(1), jnp.ones(1), 0.0,
                                                                 max_kl=0.1, steps=10)
    assert bool(accepted) and int(tries) == 3
    np.testing.assert_allclose(np.asarray(x), [0.25])
    np.testing.assert_allclose(float(kl), 0.0625)


def test_line_search_rejects_a_step_that_does_not_improve():
    f = lambda x: (-x.sum(), ((x ** 2).sum(), None))     # every step lowers the surrogate
    x, accepted, tries, _, _ = trpo.backtracking_line_search(f, jnp.zeros(1), jnp.ones(1), 0.0,
                                                             max_kl=0.1, steps=10)
    assert not bool(accepted) and int(tries) == 10
    np.testing.assert_array_equal(np.asarray(x), [0.0])


def test_one_update_stays_in_the_trust_region():
    """Measured independently: KL(pi_before || pi_after) at the probe's only observation."""
    env = probes.ActionReward()                          # obs is always 0: the batch KL is exact
    config = dataclasses.replace(CFG, max_kl=0.01)
    learner = trpo.make_learner(config, env, None)
    init = jax.jit(learner.init)
    update = jax.jit(learner.update).lower(init(jax.random.key(0))).compile(FAST)
    net = actor_critic(config, env)
    state = init(jax.random.key(3))
    for _ in range(4):
        before = net.apply(state.params, jnp.zeros((1, 1)))
        state, m = update(state)
        after = net.apply(state.params, jnp.zeros((1, 1)))
        kl = float(networks.gaussian(*before[:2]).kl_divergence(networks.gaussian(*after[:2]))[0])
        assert float(m["step_accepted"]) == 1.0 and float(m["surrogate_improvement"]) > 0
        assert 0.0 < kl <= 1.5 * config.max_kl
        np.testing.assert_allclose(float(m["approx_kl"]), kl, rtol=1e-3, atol=1e-7)
        # The natural step aims at the region's edge; the accepted one is no more than 2 halvings in.
        assert kl > config.max_kl / 16


# ----------------------------------------------------------------------------- values
def test_constant_reward_value_is_one():
    env, _, rs, metrics = _run(probes.ConstantReward)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0])[2], 1.0, atol=0.05)
    assert float(metrics["success_rate"][-1]) == 1.0


def test_observation_reward_value_follows_the_observation():
    env, _, rs, _ = _run(probes.ObservationReward)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [-1.0, 1.0])[2], [-1.0, 1.0], atol=0.1)


def test_two_step_value_is_discounted():
    env, _, rs, _ = _run(probes.TwoStep)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0, 1.0])[2], [GAMMA, 1.0], atol=0.1)


def test_truncation_is_bootstrapped():
    """V = 1 / (1 - gamma) = 10; without the bootstrap at truncation it would be ~3.6."""
    env, _, rs, _ = _run(probes.Truncation)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, [0.0])[2], 1.0 / (1.0 - GAMMA), rtol=0.1)


# ----------------------------------------------------------------------------- actions
def test_action_reward_finds_the_best_action():
    env, _, rs, _ = _run(probes.ActionReward)
    mean, std, _ = _policy_value(rs, CFG, env, [0.0])
    np.testing.assert_allclose(mean, 0.5, atol=0.1)
    assert std[0] < 0.5
    np.testing.assert_allclose(np.asarray(trpo.make_policy(rs, CFG, env)(jnp.zeros((1, 1)), None)),
                               0.5, atol=0.1)


def test_target_action_tracks_the_observation(target):
    env, _, rs, metrics = target
    obs = np.linspace(-0.6, 0.6, 7)
    np.testing.assert_allclose(_policy_value(rs, CFG, env, obs)[0][:, 0], obs, atol=0.1)
    assert float(metrics["episode_return"][-1]) > -0.1    # -E[(a - t)^2]; random: ~ -0.55


# ----------------------------------------------------------------------------- metrics, seeds
def test_metrics_are_per_update_scalars(target):
    _, _, _, m = target
    n = CFG.total_timesteps // (CFG.num_envs * CFG.num_steps)
    for k in ("episode_return", "episode_length", "success_rate", "episodes", "value_loss",
              "entropy", "approx_kl", "surrogate_improvement", "expected_improvement",
              "step_accepted", "line_search_steps", "env_steps"):
        assert m[k].shape == (n,), k
    np.testing.assert_array_equal(m["env_steps"], np.arange(1, n + 1) * CFG.num_envs * CFG.num_steps)
    assert np.all(m["approx_kl"] <= CFG.max_kl)
    assert m["step_accepted"].mean() > 0.9
    # Where a step was taken it improved the surrogate, and about as the linear model predicted.
    taken = m["step_accepted"] == 1
    assert np.all(m["surrogate_improvement"][taken] > 0)
    assert np.all(m["surrogate_improvement"][taken] <= 2.0 * m["expected_improvement"][taken])


def test_vmap_over_seeds_matches_separate_runs(target):
    env, train, _, _ = target
    keys = jax.random.split(jax.random.key(7), 2)
    batched_state, batched_metrics = _compile(CFG, env, vmapped=True)(keys)
    for i in range(2):
        state, metrics = train(keys[i])
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b[i], rtol=1e-5, atol=1e-5),
                     state.params, batched_state.params)
        for k in ("episode_return", "value_loss", "approx_kl", "line_search_steps"):
            np.testing.assert_allclose(metrics[k], batched_metrics[k][i], rtol=1e-4, atol=1e-6)
    assert not np.allclose(batched_metrics["episode_return"][0], batched_metrics["episode_return"][1])


# ----------------------------------------------------------------------------- config errors
@pytest.mark.parametrize("change, field", [
    ({"shared_encoder": True}, "shared_encoder"),
    ({"vf_minibatches": 3}, "vf_minibatches"),
    ({"max_kl": 0.0}, "max_kl"),
    ({"cg_iters": 0}, "cg_iters"),
    ({"cg_damping": -1.0}, "cg_damping"),
    ({"line_search_shrink": 1.0}, "line_search_shrink"),
    ({"fvp_subsample": 1000}, "fvp_subsample"),
    ({"total_timesteps": 100}, "total_timesteps"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        trpo.make_learner(dataclasses.replace(CFG, **change), probes.Target(), None)
