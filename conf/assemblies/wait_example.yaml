# An assembly on which waiting is the optimum (deterministic times). Task ids: A=1, B=2, C=3, D=4.
# t=0: the cobot takes D (0.2), the operator A (1.0). At 0.2 the cobot's only available task is
# C (3.0 min for the cobot, 0.5 for the operator); B (cobot only, 0.3) needs A. If the cobot then
# waits until A ends (1.0), it does B while the operator does C: 1.5 min. Without waiting the
# best schedule is 1.8 min (the operator takes C first, then A; the cobot does B after A), and
# taking C at 0.2 gives 3.5 min.
name: wait_example
tasks:
  - {id: 1, agents: [operator], operator_mean: 1.0}                   # A
  - {id: 2, agents: [cobot], cobot_time: 0.3}                         # B, after A
  - {id: 3, agents: [cobot, operator], cobot_time: 3.0, operator_mean: 0.5}  # C
  - {id: 4, agents: [cobot], cobot_time: 0.2}                         # D
precedence:
  - [1, 2]
