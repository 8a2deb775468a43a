# Beyond the paper: per-task lognormal matching the measured mean and sd (task 12: sd 0.1).
name: measured
iterations: 1
default_reward: elapsed          # the reward used by reward=auto (the default)
operator_model:
  kind: lognormal
stress:
  enabled: false
