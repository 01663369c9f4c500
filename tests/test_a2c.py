"""What is A2C's own: the Target probe's policy and its metrics (RMSprop steps, the learning rate),
its config checks.  What every learner must do is tests/test_learners.py's."""
import dataclasses

import numpy as np
import probes
import pytest
from test_learners import CONFIGS, policy_value, trained

from jaxfrenet.agents import a2c

NAME = "a2c"
CFG = CONFIGS[NAME]


@pytest.fixture(scope="module")
def target():
    return trained(NAME, "Target")


def test_target_action_tracks_the_observation(target):
    env, _, _, rs, metrics = target
    obs = np.linspace(-0.6, 0.6, 7)
    np.testing.assert_allclose(policy_value(rs, CFG, env, obs)[0][:, 0], obs, atol=0.1)
    assert float(metrics["episode_return"][-1]) > -0.15   # -E[(a - t)^2]; random: ~ -0.55


def test_metrics_follow_the_rmsprop_steps(target):
    *_, m = target
    n = len(m["env_steps"])
    np.testing.assert_allclose(m["learning_rate"][0], CFG.learning_rate)
    assert np.all(np.diff(m["learning_rate"]) < 0)          # anneal_lr=True here
    # Each RMSprop step moves the policy: never zero, never far (the first steps are the
    # largest: RMSprop's average of squared gradients starts at 0, PyTorch/SB3 style).
    assert np.all(m["approx_kl"][: n // 2] > 0) and np.all(m["approx_kl"] < 0.5)


@pytest.mark.parametrize("change, field", [
    ({"num_steps": 0}, "num_steps"),
    ({"gae_lambda": -0.1}, "gae_lambda"),
    ({"rmsprop_alpha": 1.5}, "rmsprop_alpha"),
    ({"rmsprop_eps": 0.0}, "rmsprop_eps"),
])
def test_bad_config_raises_naming_the_field(change, field):
    with pytest.raises(ValueError, match=field):
        a2c.make_learner(dataclasses.replace(CFG, **change), probes.Target(), None)
