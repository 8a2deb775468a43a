# Optuna hyperparameter search against the final greedy evaluation mean total time (minimised).
#   python -m hrc_torchrl.train -m hydra/sweeper=optuna_ddqn hydra.sweeper.n_trials=20
defaults:
  - optuna
direction: minimize
study_name: ddqn_${scenario.name}
n_trials: 20
n_jobs: 1
sampler:
  seed: 123
params:
  optim.lr: tag(log, interval(1e-4, 3e-3))
  loss.tau: tag(log, interval(1e-4, 1e-2))
  network.num_cells: choice([32,32],[64,64],[128,128])
  optim.updates_per_frame: choice(0.125,0.25,0.5)
