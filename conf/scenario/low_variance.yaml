# Paper 1: N(mean_i, 0.05), one folder per episode.
name: low_variance
iterations: 1
default_reward: elapsed          # the reward used by reward=auto (the default)
operator_model:
  kind: gaussian
  sigma: 0.05
  sigma_mode: absolute      # absolute (minutes) | relative (sigma * mean_i)
  truncate_frac: 0.1        # truncated below at 10% of the task mean
stress:
  enabled: false
