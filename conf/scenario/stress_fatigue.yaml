# Beyond the paper: the stress setup (15 folders per episode, docs/model.md §4) worked by one
# operator of the population (docs/populations.md) whose pace slows with stress: every operator
# duration is multiplied by exp(fatigue * Λ) when the task is assigned, so resting buys speed,
# not only a smaller penalty. Its default reward (reward=auto) is eq. 3 (`stress`), as in `stress`.
defaults:
  - /population@operator_model: default
  - _self_
name: stress_fatigue
iterations: 15
default_reward: stress
operator_model:
  fatigue: 0.2               # Λ = Λ* = 0.6: 13 % slower
stress:
  enabled: true
  rate: 0.02
  source: operator
  rest_mode: scale
  eta: 0.1
  rest_minutes: 1.0
  threshold: 0.6
  max_consecutive_rests: 10
  allow_rest: true
