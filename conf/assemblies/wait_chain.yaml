# An 8-task assembly with a chain (1 -> 2 -> 6, 3 -> 5 -> 6: a join) and a late common task
# (8, after 1) on which the open-loop `static` optimum (2.6 min at the nominal times) idles: the
# best schedule that never idles takes 3.0 min (exhaustive search, deterministic times). With
# env.waiting=true the online schedulers can wait too (docs/waiting.md).
name: wait_chain
tasks:
  - {id: 1, agents: [operator], operator_mean: 1.0, operator_sd: 0.1}
  - {id: 2, agents: [cobot], cobot_time: 0.4}
  - {id: 3, agents: [cobot, operator], cobot_time: 2.0, operator_mean: 0.6, operator_sd: 0.06}
  - {id: 4, agents: [cobot], cobot_time: 0.3}
  - {id: 5, agents: [operator], operator_mean: 0.5, operator_sd: 0.05}
  - {id: 6, agents: [cobot, operator], cobot_time: 0.5, operator_mean: 0.8, operator_sd: 0.08}
  - {id: 7, agents: [cobot], cobot_time: 0.6}
  - {id: 8, agents: [cobot, operator], cobot_time: 1.2, operator_mean: 0.4, operator_sd: 0.04}
precedence:
  - [1, 2]
  - [3, 5]
  - [2, 6]
  - [5, 6]
  - [1, 8]
