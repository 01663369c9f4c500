# DDPG on the reference preset (the released code's lane commands, reward and 5 x 9 observation).
#
# 4.5M steps, where the paper preset takes 1M: on this preset DDPG's validation return is still
# rising at 1.5M steps and keeps rising to 4.5M (docs/experiments/reference-preset.md).
algo:
  total_timesteps: 4500000
