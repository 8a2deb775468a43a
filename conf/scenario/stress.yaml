# Paper 4: N(mean_i, 0.05) with the stress model of docs/model.md §4, 15 folders per episode.
# Its default reward (reward=auto) is eq. 3 (`stress`): python -m hrc_torchrl.train scenario=stress
name: stress
iterations: 15
default_reward: stress          # the reward used by reward=auto (the default)
operator_model:
  kind: gaussian
  sigma: 0.05
  sigma_mode: absolute
  truncate_frac: 0.1
stress:
  enabled: true
  rate: 0.02                 # lambda, stress per minute of operator work (eq. 1)
  source: operator           # operator | both
  rest_mode: scale           # scale: L <- (1 - eta) L ; subtract: L <- max(0, L - eta)
  eta: 0.1
  rest_minutes: 1.0
  threshold: 0.6             # Lambda*, used by metrics and by reward=stress
  max_consecutive_rests: 10
  allow_rest: true
