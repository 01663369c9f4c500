"""What is TRPO's own: conjugate gradient, Fisher-vector products, the line search, the trust
region, its config checks.  What every learner must do is tests/test_learners.py's."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import probes
import pytest
from jax.flatten_util import ravel_pytree
from test_learners import CONFIGS, policy_value, trained

from jaxfrenet.agents import networks, trpo
from jaxfrenet.agents.onpolicy import actor_critic

NAME = "trpo"
CFG = CONFIGS[NAME]


@pytest.fixture(scope="module")
def target():
    return trained(NAME, "Target")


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
    update = jax.jit(learner.update).lower(init(jax.random.key(0))).compile()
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


# ----------------------------------------------------------------------------- the Target probe
def test_target_action_tracks_the_observation(target):
    env, _, _, rs, metrics = target
    obs = np.linspace(-0.6, 0.6, 7)
    np.testing.assert_allclose(policy_value(rs, CFG, env, obs)[0][:, 0], obs, atol=0.1)
    assert float(metrics["episode_return"][-1]) > -0.1    # -E[(a - t)^2]; random: ~ -0.55


def test_metrics_stay_in_the_trust_region(target):
    *_, m = target
    assert np.all(m["approx_kl"] <= CFG.max_kl)
    assert m["step_accepted"].mean() > 0.9
    # Where a step was taken it improved the surrogate, and about as the linear model predicted.
    taken = m["step_accepted"] == 1
    assert np.all(m["surrogate_improvement"][taken] > 0)
    assert np.all(m["surrogate_improvement"][taken] <= 2.0 * m["expected_improvement"][taken])


# ----------------------------------------------------------------------------- config errors
@pytest.mark.parametrize("change, field", [
    ({"shared_encoder": True}, "shared_encoder"),
    ({"vf_minibatches": 3}, "vf_minibatches"),
    ({"max_kl": 0.0}, "max_kl"),
    ({"cg_iters": 0}, "cg_iters"),
    ({"cg_damping": -1.0}, "cg_damping"),
    ({"line_search_shrink": 1.0}, "line_search_shrink"),
    ({"fvp_subsample": 1000}, "fvp_subsample"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        trpo.make_learner(dataclasses.replace(CFG, **change), probes.Target(), None)
