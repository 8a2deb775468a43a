# Beyond the paper: one operator of the population (docs/populations.md) works a shift of 10
# consecutive folders per episode: its pace, its days and its learning carry across the folders.
defaults:
  - /population@operator_model: default
  - _self_
name: shift
iterations: 10
default_reward: elapsed          # the reward used by reward=auto (the default)
stress:
  enabled: false
