"""Configuration of the command-line front ends: schema, presets, overrides, saved runs, errors.

A training run is described by one tree::

    algo:   {name: ddpg, <the learner's dataclass fields>}
    env:    {preset, action_mode, lane_planner, ..., params: {<EnvParams fields>}}
    num_envs, total_timesteps, seed, num_seeds, run_dir, resume, chunk_updates, ...

built as OmegaConf structured configs over the dataclasses (the learners'
own config dataclasses hold their published defaults), then updated by

1. the preset file ``jaxfrenet/presets/<algo>-<env preset>.yaml`` if it exists
   (tuned settings that differ from the dataclass defaults for that pairing),
2. Hydra-style ``key=value`` overrides from the command line
   (``algo=ppo env.preset=reference algo.learning_rate=3e-4 num_envs=1024``).

Errors in user input raise :class:`ConfigError` with one line that names the
key, says what is allowed and suggests the nearest valid key; the front-ends
turn it into exit status 2.

* :mod:`.tree` -- the dataclasses, :func:`schema`, the range checks, and what a
  config builds (the learner config, the env, its params, the device mesh);
* :mod:`.cli` -- :func:`parse` of the command line and its sweeps, and :func:`key_values`
  of the smaller commands;
* :mod:`.saved` -- a run directory's ``config.yaml`` loaded and upgraded
  (:func:`load_saved`, :func:`from_saved`), and :func:`command_line`, which retrains it;
* :mod:`.usage` -- the ``--help`` text.
"""
from jaxfrenet.config.cli import SWEEP_PREFIX, key_values, parse, split_overrides, sweep_fields, sweep_grid
from jaxfrenet.config.saved import (
                                    LEGACY_DEFAULTS,
                                    LEGACY_TRAIN_DEFAULTS,
                                    command_line,
                                    from_saved,
                                    load_saved,
                                    upgrade_saved,
)
from jaxfrenet.config.tree import (
                                    ENCODER_FIELDS,
                                    PRESET_DIR,
                                    SELECT_BY,
                                    ConfigError,
                                    EnvConfig,
                                    TrainConfig,
                                    algo_config,
                                    all_keys,
                                    check_ranges,
                                    checked_params,
                                    env_params,
                                    env_params_fields,
                                    learner,
                                    make_env,
                                    make_mesh,
                                    schema,
                                    select_column,
                                    suggest,
)
from jaxfrenet.config.usage import HELP_WIDTH, field_help, help_text

__all__ = ["learner", "ConfigError", "TrainConfig", "EnvConfig", "schema", "parse", "from_saved",
           "upgrade_saved", "load_saved", "LEGACY_DEFAULTS", "LEGACY_TRAIN_DEFAULTS", "SELECT_BY", "select_column",
           "help_text", "algo_config", "make_env", "make_mesh", "env_params", "checked_params", "key_values",
           "PRESET_DIR", "command_line", "sweep_grid", "sweep_fields", "SWEEP_PREFIX", "ENCODER_FIELDS",
           "HELP_WIDTH", "field_help", "suggest", "env_params_fields", "all_keys", "check_ranges", "split_overrides"]
