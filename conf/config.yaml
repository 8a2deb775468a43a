# Entry config of `python -m hrc_torchrl.train`. Each group holds the settings of one stage:
# problem (assembly, scenario, reward) -> env -> collector (incl. ε-greedy) -> buffer -> network
# -> loss -> optim -> train (budget, validation) -> logger / checkpointing. Table II
# (docs/model.md §6) values are the defaults.
# A scenario's own training settings (the paper's setups differ in budget and ε schedule) live
# in the stage they belong to, in a file named after the scenario that Hydra adds when it exists:
#   conf/train/scenario/stress.yaml       train.episodes: 500 (15 folders per episode)
#   conf/collector/scenario/bimodal.yaml  collector.eps_anneal_iterations: 3000
# Overrides on the command line (train.episodes=600) still win.
defaults:
  - scenario: high_variance
  - reward: auto
  - env: default
  - collector: default
  - optional collector/scenario@collector: ${scenario}
  - buffer: default
  - network: mlp
  - loss: ddqn
  - optim: adam
  - train: default
  - optional train/scenario@train: ${scenario}
  - logger: wandb
  - checkpointing: default
  - override hydra/job_logging: stdout   # log lines to the console only (no empty train.log per run)
  - _self_

assembly: folder            # a name in conf/assemblies/ or a path to an assembly YAML (docs/assembly.md)
seed: 0                     # drives env, exploration, network init and replay sampling
resume: null                # run directory or checkpoint file to continue from
run_name: ${scenario.name}-ddqn-s${seed}-${now:%Y%m%d-%H%M%S}

# run directories name the scenario, the assembly (its name, or a YAML path's stem) and the seed
hydra:
  run:
    dir: outputs/train/${scenario.name}/${now:%Y-%m-%d_%H-%M-%S}-${assembly_name:${assembly}}-s${seed}
  sweep:
    dir: multirun/train/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}-${scenario.name}-${assembly_name:${assembly}}-s${seed}
  job:
    chdir: false
