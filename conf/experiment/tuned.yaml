# @package _global_
# Beyond the paper: the Double DQN recipe that ties the online `dispatch` baseline (does not beat it)
# on the setup-1 scenarios (high_variance, bimodal), found by the search in docs/tuning.md. A seed
# ensemble of it (evaluate checkpoint=[run_s0,run_s1,...]) beats `dispatch` on high_variance; so
# does one run's weight average (train.weight_average_from=0.5, averaged.pt) on 10000 test folders.
#   python -m hrc_torchrl.train +experiment=tuned scenario=high_variance
# Same learner and network as docs/model.md Table II; what changes:
# - observation `extended` (elapsed time of each task in progress, iteration clock, ...),
# - potential-based reward shaping (reward.shaping=makespan; leaves the optimal policy unchanged),
# - 8x the training budget, the learning rate decayed linearly to 1e-4, and best.pt chosen on
#   1000 validation folders instead of 200.
env:
  obs_mode: extended
reward:
  shaping: makespan
optim:
  lr_end: 0.0001
train:
  episodes: 48000
  eval_episodes: 1000
  eval_every_frames: 20000
