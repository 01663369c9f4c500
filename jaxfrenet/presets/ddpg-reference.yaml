# DDPG on the reference preset (the released code's lane commands, reward and 5 x 9 observation).
#
# Three times the paper preset's former 1.5M steps (3M since its demonstrations, which this
# preset has none of: the baselines do not drive its lane commands).  Here the learning curve is
# still rising at 1.5M steps: a 1.5M run's validation return was 39.8 at 1.0M and 40.4 at its end
# (training return 38.5), a 4.5M run's 41.3 at its end (training return 40.0; seed 0 on an Intel
# Xeon).  In the paper preset, with the observation critic, more steps drove slower (3M steps
# with gamma 0.95: Speed 68 against 79 with 1.5M, on an AMD EPYC).  4.5M steps train in about 3
# minutes with the observation critic, 6 with the state critic (critic_input, the default since
# 2026-12-15: test-set return 41.6 against 40.9).
algo:
  total_timesteps: 4500000
