# Weights & Biases, offline unless mode=online: `wandb sync <run_dir>/wandb/offline-run-*` later.
backend: wandb
mode: offline               # offline | online | disabled
project: hrc_torchrl
entity: null
group: ${scenario.name}
job_type: train
tags: [ddqn, "${scenario.name}", "${reward.kind}"]
log_every_frames: 2048
