# @package _global_
# Beyond the paper: the recipe for the operator-population scenarios (docs/populations.md §6):
#   python -m hrc_torchrl.train +experiment=population scenario=population   (or scenario=shift)
# - observation `adaptive`: the planning features on this operator's expected times (an online
#   estimate of its pace from its completed tasks, carried across a shift's folders) plus the
#   estimate itself; every episode is a new operator of the population (domain randomisation);
# - potential-based reward shaping (reward.shaping=makespan; leaves the optimal policy unchanged).
# The scenario's own budget is kept (6000 folders: about 2 min on a busy 2-core CPU).
env:
  obs_mode: adaptive
reward:
  shaping: makespan
