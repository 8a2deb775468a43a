# @package _global_
# Beyond the paper: the recipe for the operator-population scenarios (docs/populations.md §6):
#   python -m hrc_torchrl.train +experiment=population scenario=population   (or scenario=shift)
# - observation `hedged`: the planning features on this operator's expected times (an online
#   estimate of its pace from its completed tasks, carried across a shift's folders), each
#   candidate's expected makespan under that estimate's uncertainty, plus the estimate itself;
#   every episode is a new operator of the population (domain randomisation);
# - potential-based reward shaping (reward.shaping=makespan; leaves the optimal policy unchanged);
# - the residual Q-network on the rule the planning features encode (network.prior=makespan): the
#   untrained greedy policy is dispatch_hedged, and best.pt is the validated best network, so
#   the recipe never ends below that rule on the validation folders (a trained network replaces
#   the rule only with a paired 95 % interval above 0: checkpointing.best_gate). A plain MLP on
#   the same observation (measured on adaptive) trails dispatch (docs/populations.md §7):
#   network.prior=none.
# The scenario's own budget is kept (6000 folders: 1-2.5 min on the 2-core CPU). On
# stress_fatigue the residual's rule rests as dispatch_rest_ahead's does (docs/populations.md §6).
env:
  obs_mode: hedged
reward:
  shaping: makespan
network:
  prior: makespan
