# PPO on the reference preset (the released code's lane commands, reward and 5 x 9 observation).
#
# TRPO's rollout layout, 1024 envs x 8 steps, instead of 4096 x 16: the same 10M steps then make
# 1220 updates instead of 152.  With 152, PPO never learned to change lanes here (test-set return
# 16.6, training return 11.7 after 10M steps; 15.7 with ent_coef=0 too); with 1220 it reaches
# 37.6 (seed 0 on an Intel Xeon; TRPO 39.7).  The paper preset keeps 4096 x 16 (95 % success).
algo:
  num_envs: 1024
  num_steps: 8
