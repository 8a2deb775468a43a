# Entry config of `python -m hrc_torchrl.evaluate` (docs/model.md §6): every scheduler on the same folders.
#   python -m hrc_torchrl.evaluate scenario=high_variance checkpoint=PATH
# Same groups as config.yaml; reward=auto is the scenario's own reward (eq. 3 for `stress`), so
# `return` is the paper's. The config.yaml written next to the results is the one actually used.
defaults:
  - scenario: high_variance
  - reward: auto
  - env: default
  - logger: wandb         # wandb (offline) | none | csv (= none here: the results files are always written)
  # each scheduler's settings: scheduler.<block>.<key> (conf/scheduler/<block>.yaml)
  - scheduler@scheduler.static_saa: static_saa
  - scheduler@scheduler.dispatch: dispatch
  - scheduler@scheduler.rollout: rollout
  - scheduler@scheduler.random: random
  - scheduler@scheduler.clairvoyant: clairvoyant
  - override hydra/job_logging: stdout   # log lines to stdout only: no empty evaluate.log
  - _self_

assembly: folder            # a name in conf/assemblies/ or a path to an assembly YAML (docs/assembly.md)
seed: 0                 # env seed (unused by the replayed folders; kept for the factory)
episodes: 1000          # evaluation folders (episodes), the same for every scheduler
eval_seed: 10000        # seeds the sampled folders; disjoint from training seeds (< 10000)
replay: null            # a recorded-executions CSV (docs/populations.md §5): run on its folders
                        # instead of sampled ones (episodes unused; missing entries imputed)
replay_imputation: mean # mean | draw: a missing entry gets the mean of the operator's recorded
                        # durations of that task, or one of them drawn (seeded by eval_seed)
checkpoint: null        # trained checkpoint (.pt or run dir) for `rl`; null = non-learning only
                        # a list [run_a,run_b,...]: `rl` is greedy on the mean of their Q-values
                        # it must have been trained on the same assembly (content hash);
                        # `rl` runs with the checkpoint's env.obs_mode (passing another is refused)
device: cpu             # device of the eval envs and of the loaded policy
max_envs: 1000          # folders simulated at once per scheduler (memory bound)
num_threads: 1          # torch intra-op threads: the batched ops are small, extra threads only
                        # contend (10x slower on a busy 2-core machine); null = torch's default
run_name: ${scenario.name}-eval-e${eval_seed}-${now:%Y%m%d-%H%M%S}

# W&B (the `logger` group, as in training; offline: `wandb sync <run dir>/wandb/offline-run-*`):
# one run per evaluation holding the summary table (wandb.Table) and the figures (wandb.Image).
logger:
  job_type: eval
  group: ${scenario.name}
  tags: [eval, "${scenario.name}", "${reward.kind}"]

# Which to run, in table order; inapplicable ones are skipped with a note (clairvoyant: setup 1
# only; static_rest: stress setup only; rl: needs a checkpoint). dispatch_greedy is the textbook
# rule (exclusive tasks first, longest first, common tasks to whichever agent frees first).
# `rollout` (dispatch + a one-step Monte Carlo look-ahead, setup 1) is not in the default list:
# 40-50 min per 1000 folders on 2 CPU cores; add it by name, e.g. "schedulers=[dispatch,rollout]".
# Also registered, add them by name (docs/populations.md §4): dispatch_adaptive (dispatch on an
# online estimate of this operator's pace), dispatch_hedged (dispatch_adaptive ranking by the
# expected makespan under the estimate's uncertainty), dispatch_rest_ahead (stress setup: dispatch
# with a rest rule that anticipates the next folder's stress), e.g.
# "schedulers=[dispatch,dispatch_adaptive,dispatch_hedged]".
schedulers: [static, static_rest, static_saa, dispatch, dispatch_greedy, random, rl, clairvoyant]
# Paired differences (this scheduler - ref, on the same folders, bootstrap CIs): one `vs_<ref>` entry
# in results.json (mean, and under "p95" the difference of the 95th percentiles) and two table
# columns per ref that was run (Δ mean, Δ p95), e.g. paired_with=[static,dispatch].
paired_with: [static]

bootstrap:
  resamples: 10000      # paired difference vs static: percentile bootstrap of the mean
  confidence: 0.95
  seed: 40000

output:
  csv: true             # episodes.csv, one row per folder and scheduler
  figures: true
  gantt: [static, dispatch, rl]   # Gantt charts for these schedulers (if run)
  gantt_episode: 0      # which folder
  gantt_iterations: 2   # setup 2: draw the first n iterations only (null = all)
  print_table: true

hydra:
  run:
    dir: outputs/evaluate/${scenario.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/evaluate/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
