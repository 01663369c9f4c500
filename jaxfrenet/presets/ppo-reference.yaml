# PPO on the reference preset (the released code's lane commands, reward and 5 x 9 observation).
#
# TRPO's rollout layout, 1024 envs x 8 steps, instead of 4096 x 16: the same 10M steps then make
# 1220 updates instead of 152, enough for PPO to learn to change lanes on this preset
# (docs/experiments/reference-preset.md).  The paper preset keeps 4096 x 16.
algo:
  num_envs: 1024
  num_steps: 8
