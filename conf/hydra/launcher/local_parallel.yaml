# Local parallel sweeps (joblib): python -m hrc_torchrl.train -m hydra/launcher=local_parallel seed=0,1,2
defaults:
  - joblib
n_jobs: 2                   # parallel jobs on this machine (each job uses train.num_threads threads)
backend: loky
prefer: processes
