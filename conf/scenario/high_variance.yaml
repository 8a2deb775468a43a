# Paper 2: N(mean_i, 0.2), one folder per episode.
name: high_variance
iterations: 1
default_reward: elapsed          # the reward used by reward=auto (the default)
operator_model:
  kind: gaussian
  sigma: 0.2
  sigma_mode: absolute
  truncate_frac: 0.1
stress:
  enabled: false
