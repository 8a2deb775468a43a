# Paper 3: N(mean_i, 0.05); task 14 is a mixture 0.9 N(mean, 0.05) + 0.1 N(mean + 1.0, 0.05).
name: bimodal
iterations: 1
default_reward: elapsed          # the reward used by reward=auto (the default)
operator_model:
  kind: bimodal
  sigma: 0.05
  sigma_mode: absolute
  truncate_frac: 0.1
  mixture_task: 14
  mixture_prob: 0.1
  mixture_shift: 1.0
  mixture_sigma: 0.05
stress:
  enabled: false
