# Entry config of `python -m hrc_torchrl.train`. Groups mirror the pipeline stages.
defaults:
  - assembly: folder
  - scenario: high_variance
  - reward: elapsed
  - env: default
  - _self_

seed: 0
