"""jaxfrenet.config: one-line help per field, the command line's checks, saved configs and preset files."""
import dataclasses

import pytest

from jaxfrenet import config as C
from jaxfrenet.agents import LEARNERS
from jaxfrenet.agents.networks import EncoderConfig
from jaxfrenet.env.state import EnvParams


def test_every_config_field_explains_itself_in_one_line_of_help():
    for cls in [C.TrainConfig, C.EnvConfig, EnvParams, EncoderConfig] + [spec.config for spec in LEARNERS.values()]:
        helps = C.field_help(cls)
        for f in dataclasses.fields(cls):
            assert helps.get(f.name), f"{cls.__name__}.{f.name} has no docstring"
            assert "\n" not in helps[f.name], f"{cls.__name__}.{f.name}'s docstring is not one line"
    wide = [ln for ln in C.help_text().splitlines() if len(ln) > C.HELP_WIDTH]
    assert not wide, wide


def test_ddpg_demonstrators_the_command_line_refuses():
    """A custom demonstrator comes only from Python; the baselines drive only trajectory actions."""
    with pytest.raises(C.ConfigError, match="custom takes a demonstrator passed to make_learner"):
        C.parse(["algo=ddpg", "algo.demo=custom"])
    with pytest.raises(C.ConfigError, match="env.preset=reference with action mode continuous; choose auto or none"):
        C.parse(["algo=ddpg", "env.preset=reference", "algo.demo=safe"])
    assert C.algo_config(C.parse(["algo=ddpg", "env.preset=reference"])).demo == "none"      # the default
    assert C.algo_config(C.parse(["algo=ddpg", "env.preset=reference", "algo.demo=auto"])).demo == "auto"


def test_a_saved_config_missing_a_changed_default_keeps_the_old_value():
    """Runs saved before DDPG's critic_layer_norm and bootstrap_at_goal (both default True)
    existed were trained without them, those saved before critic_input with the
    observation critic, those saved before demo without demonstrations, and those saved
    before obs_storage (DDPG's and DQN's) with a full replay, the layout of their checkpoints."""
    from omegaconf import OmegaConf

    cfg = C.parse(["algo=ddpg"])
    assert cfg.algo.critic_layer_norm is True
    saved = OmegaConf.create(OmegaConf.to_container(cfg))
    assert C.from_saved(saved).algo.critic_layer_norm is True          # saved: kept
    assert (cfg.algo.critic_input, cfg.algo.demo) == ("observation", "none")   # the paper's agent again
    for key in C.LEGACY_DEFAULTS["ddpg"]:
        assert cfg.algo[key] in (True, "observation", "none", "auto")   # today's default
        del saved.algo[key]
    old = C.from_saved(saved)
    assert old.algo.critic_layer_norm is False and C.algo_config(old).critic_layer_norm is False
    assert old.algo.bootstrap_at_goal is False and C.algo_config(old).bootstrap_at_goal is False
    assert C.algo_config(old).critic_input == "observation"
    assert C.algo_config(old).demo == "none" and C.algo_config(old).obs_storage == "full"
    assert set(C.LEGACY_DEFAULTS["ddpg"]) == {"critic_layer_norm", "bootstrap_at_goal", "critic_input", "demo",
                                              "obs_storage"}
    dqn = OmegaConf.create(OmegaConf.to_container(C.parse(["algo=dqn"])))
    del dqn.algo["obs_storage"]
    assert C.algo_config(C.from_saved(dqn)).obs_storage == "full"
    ppo = OmegaConf.create(OmegaConf.to_container(C.parse(["algo=ppo"])))
    assert C.upgrade_saved(ppo) == ppo
    # A run saved before the validation set picked best.jfc by training success, and still does.
    assert ppo.validation_scenarios == 1000
    del ppo["validation_scenarios"]
    assert C.from_saved(ppo).validation_scenarios == 0


def test_a_run_saved_while_all_pairs_was_the_default_keeps_the_search_it_trained_with():
    """env.leader_search=auto (the realism setting's) replaced all_pairs as the default.  A saved run whose
    traffic changed lanes searched all pairs and keeps doing so; for one whose traffic kept its lanes the
    search had no effect, and it reads as auto (in the realistic setting it meets that setting's traffic)."""
    from omegaconf import OmegaConf

    def saved(*args, drop=False):
        cfg = OmegaConf.create(OmegaConf.to_container(C.parse(["algo=ddpg", *args])))
        if drop:
            del cfg.env["leader_search"]
        return cfg

    read = lambda cfg: C.from_saved(cfg).env.leader_search
    assert read(saved("env.leader_search=all_pairs")) == "auto"
    assert read(saved(drop=True)) == "auto"
    assert read(saved("env.realism=realistic", "env.leader_search=all_pairs")) == "all_pairs"
    assert read(saved("env.traffic_lane_changes=true", drop=True)) == "all_pairs"
    assert read(saved("env.realism=realistic", "env.leader_search=lane_order")) == "lane_order"
    assert read(saved("env.realism=realistic")) == "auto"          # saved today: as it is
    assert C.make_env(C.from_saved(saved("env.realism=realistic", "env.leader_search=all_pairs"))) \
        .options.leader_search == "all_pairs"


def test_a_preset_file_sets_the_defaults_of_its_pairing_only():
    """jaxfrenet/presets/<algo>-<env preset>.yaml (on the reference preset DDPG trains 4.5M
    steps, PPO rolls out 1024 envs x 8 steps); the other pairings keep the dataclass defaults,
    and the command line still wins."""
    steps = lambda *args: C.algo_config(C.parse(list(args))).total_timesteps
    assert (C.PRESET_DIR / "ddpg-reference.yaml").exists()
    assert steps("algo=ddpg", "env.preset=reference") == 4_500_000
    assert steps("algo=ddpg") == 1_000_000                         # the main job: the paper preset
    assert steps("algo=dqn", "env.preset=reference") == 2_000_000
    assert steps("algo=ddpg", "env.preset=reference", "algo.total_timesteps=1e6") == 10**6
    assert steps("algo=ddpg", "env.preset=reference", "total_timesteps=2e6") == 2 * 10**6
    ppo = lambda *args: C.algo_config(C.parse(["algo=ppo", *args]))
    assert (ppo("env.preset=reference").num_envs, ppo("env.preset=reference").num_steps) == (1024, 8)
    assert (ppo().num_envs, ppo().num_steps) == (4096, 16)
    assert ppo("env.preset=reference", "num_envs=64").num_envs == 64


def test_command_line_names_only_what_differs_from_the_defaults():
    """A saved run's config gives back the training command a table column names."""
    cfg = C.parse(["algo=ddpg", "algo.critic_input=state", "algo.demo=safe", "total_timesteps=3e6", "seed=4",
                   "run_dir=/tmp/x", "env.params.max_steps=50", "num_envs=128"])
    assert C.command_line(cfg) == ("python -m jaxfrenet.train algo=ddpg algo.total_timesteps=3000000 "
                                   "algo.num_envs=128 algo.critic_input=state algo.demo=safe "
                                   "env.params.max_steps=50")
    assert C.command_line(C.parse(["algo=dqn", "env.preset=reference", "seed=2"])) == \
        "python -m jaxfrenet.train algo=dqn env.preset=reference"
