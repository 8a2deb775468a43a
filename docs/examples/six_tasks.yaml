# A six-task assembly: two tasks for the operator only, two for the cobot only, two common tasks
# that either agent may do, and one precedence pair. Times in minutes. See docs/assembly.md.
name: six_tasks
measured_sd_default: 0.1   # sd used by the `measured` scenario where operator_sd is null
tasks:
  - {id: 1, agents: [operator], operator_mean: 0.60, operator_sd: 0.10}
  - {id: 2, agents: [operator], operator_mean: 0.45, operator_sd: 0.08}
  - {id: 3, agents: [cobot, operator], cobot_time: 0.70, operator_mean: 0.55, operator_sd: 0.09}
  - {id: 4, agents: [cobot, operator], cobot_time: 0.40, operator_mean: 0.50, operator_sd: null}
  - {id: 5, agents: [cobot], cobot_time: 0.50}
  - {id: 6, agents: [cobot], cobot_time: 0.80}
precedence:
  - [1, 5]   # task 5 (cobot) may start only once task 1 (operator) is done
