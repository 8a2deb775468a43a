# Beyond the paper, setup 1: each episode is one folder of a random operator of the population
# (docs/populations.md) on a random day at a random point of learning. Other parameters:
# population@scenario.operator_model=fitted_synthetic (or a block written by hrc_torchrl.fit).
defaults:
  - /population@operator_model: default
  - _self_
name: population
iterations: 1
default_reward: elapsed          # the reward used by reward=auto (the default)
stress:
  enabled: false
