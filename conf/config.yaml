# Entry config of `python -m hrc_torchrl.train`. Groups mirror the pipeline stages:
# problem (assembly, scenario, reward) -> env -> collector -> buffer -> network -> loss -> optim
# -> logger / checkpoint. Table II (docs/model.md §6) values are the defaults.
defaults:
  - scenario: high_variance
  - reward: auto
  - env: default
  - collector: default
  - buffer: default
  - network: mlp
  - loss: ddqn
  - optim: adam
  - train: default
  - logger: wandb
  - checkpointing: default
  - _self_

assembly: folder            # a name in conf/assemblies/ or a path to an assembly YAML (docs/assembly.md)
seed: 0                     # drives env, exploration, network init and replay sampling
resume: null                # run directory or checkpoint file to continue from
run_name: ${scenario.name}-ddqn-s${seed}-${now:%Y%m%d-%H%M%S}

hydra:
  run:
    dir: outputs/train/${scenario.name}/${now:%Y-%m-%d_%H-%M-%S}-s${seed}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${scenario.name}-s${seed}
  job:
    chdir: false
