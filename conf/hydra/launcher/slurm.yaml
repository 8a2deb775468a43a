# SLURM sweeps (submitit): one SLURM job per Hydra job.
#   python -m hrc_torchrl.train -m hydra/launcher=slurm hydra.launcher.partition=gpu \
#       hydra.launcher.timeout_min=120 hydra.launcher.cpus_per_task=4 hydra.launcher.gpus_per_node=1 \
#       env.device=cuda scenario=low_variance,high_variance,bimodal seed=0,1,2
defaults:
  - submitit_slurm
partition: null             # your cluster's partition
timeout_min: 60
cpus_per_task: 2
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 8
nodes: 1
name: ${hydra.job.name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
array_parallelism: 64
setup: []                   # shell lines run before each job, e.g. ["source .venv/bin/activate"]
