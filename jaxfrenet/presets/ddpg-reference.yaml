# DDPG on the reference preset (the released code's lane commands, reward and 5 x 9 observation).
#
# Three times the budget of the paper preset's 1.5M steps.  Here the learning curve is still
# rising at 1.5M steps (validation return 39.8 at 1.0M, 40.4 at 1.5M, 41.3 at 4.5M; training
# return 38.5 at 1.5M, 40.0 at 4.5M, seed 0 on an Intel Xeon), while in the paper preset more
# steps drive slower (3M steps: Speed 68 against 77).  4.5M steps train in about 3 minutes.
algo:
  total_timesteps: 4500000
