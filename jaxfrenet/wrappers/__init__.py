"""Adapters to other ecosystems (Gymnasium, Stable-Baselines3).  Import the submodule you need."""
