"""The gymnax-interface adapter: gymnax's calls and spaces, the fast vmapped path, a PureJaxRL-style loop."""
import jax
import numpy as np
import pytest
from conftest import optional_extra
from purejaxrl_ppo import make_train

import jaxfrenet.wrappers.gymnax as jfx


def test_make_returns_env_and_params_with_gymnax_spaces_and_five_values():
    env, params = jfx.make(preset="paper", action_mode="continuous")
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.all(a == b)), params, env.default_params))
    assert env.action_space(params).shape == (3,) and env.observation_space(params).shape == (30, 30)
    assert env.num_actions == 3
    key = jax.random.key(0)
    obs, state = jax.jit(env.reset)(key, params)       # compiled whole, not dispatched op by op
    assert obs.shape == (30, 30) and bool(env.observation_space(params).contains(obs))
    action = env.action_space(params).sample(jax.random.key(1))
    out = jax.jit(env.step)(key, state, action, params)
    assert len(out) == 5
    obs2, _, reward, done, info = out
    assert obs2.shape == (30, 30) and reward.shape == () and done.dtype == bool
    # Truncated episodes are bootstrapped: the discount is 0 only where terminated.
    assert float(info["discount"]) == 1.0 - float(info["terminated"])
    assert bool(done) == bool(info["terminated"] | info["truncated"])
    np.testing.assert_array_equal(np.asarray(info["final_observation"]), np.asarray(info["final_obs"]))


def test_discrete_and_gymnax1_step_api():
    env, params = jfx.make(preset="reference", action_mode="discrete", step_api="gymnax1")
    space = env.action_space(params)
    assert space.n == 3 and env.num_actions == 3
    obs, state = jax.jit(env.reset)(jax.random.key(2), params)
    out = jax.jit(env.step)(jax.random.key(3), state, space.sample(jax.random.key(4)), params)
    assert len(out) == 6 and out[3].dtype == bool and out[4].dtype == bool
    with pytest.raises(ValueError, match="step_api"):
        jfx.make(step_api="five")


def test_step_env_does_not_reset_and_matches_step_before_the_reset():
    env, params = jfx.make(preset="paper")
    obs, state = jax.jit(env.reset)(jax.random.key(5), params)
    a = env.action_space(params).sample(jax.random.key(6))
    k_step = jax.random.split(jax.random.key(7))[0]          # the key ``step`` hands its transition
    o_env, s_env, r_env, term_env, _ = jax.jit(env.step_env)(k_step, state, a, params)
    o, _, r, _, info = jax.jit(env.step)(jax.random.key(7), state, a, params)
    np.testing.assert_allclose(np.asarray(info["final_observation"]), np.asarray(o_env), atol=1e-6)
    np.testing.assert_allclose(float(r), float(r_env), rtol=1e-6)
    assert int(s_env.step) == 1


def test_subclasses_gymnax_environment_when_installed():
    gymnax = optional_extra("gymnax", "gymnax", skip=True)
    from gymnax.environments import spaces
    env, params = jfx.make()
    assert isinstance(env, gymnax.environments.environment.Environment)
    assert isinstance(env.action_space(params), spaces.Box)


@pytest.mark.slow
def test_purejaxrl_style_ppo_learns_past_random_on_the_paper_preset():
    """PPO, 64 envs x 32 steps x 40 updates (82k env steps), against uniform random actions."""
    env, params = jfx.make(preset="paper", action_mode="continuous")
    key = jax.random.key(0)
    random_returns, _ = jax.jit(make_train(env, params, num_updates=10, random_actions=True))(key)
    ppo_returns, finished = jax.jit(make_train(env, params, num_updates=40))(key)
    random_mean, ppo_last = float(np.mean(random_returns)), float(np.mean(np.asarray(ppo_returns)[-10:]))
    assert int(np.asarray(finished)[-10:].min()) > 0
    assert ppo_last > 1.2 * random_mean, (ppo_last, random_mean)
