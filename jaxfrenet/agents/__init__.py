"""Learners (PPO, A2C, TRPO, DDPG, DQN), their networks, and the baseline drivers."""
