# Default colour-sample folder (docs/model.md §1). Times in minutes.
# agents: which agent may do the task (cobot, operator, or both = "common").
# cobot_time: deterministic cobot duration (required iff the cobot may do the task).
# operator_mean / operator_sd: operator nominal mean and measured sd (required iff the operator may
#   do the task; operator_sd may be null where it was never measured -> measured_sd_default).
# operator_n: number of measured samples (documentation only).
name: folder
measured_sd_default: 0.1   # sd used by the `measured` model where operator_sd is null (task 12)
tasks:
  - {id: 1,  agents: [operator], operator_mean: 0.505, operator_sd: 0.082, operator_n: 120}
  - {id: 2,  agents: [operator], operator_mean: 0.688, operator_sd: 0.126, operator_n: 120}
  - {id: 3,  agents: [operator], operator_mean: 0.343, operator_sd: 0.056, operator_n: 120}
  - {id: 4,  agents: [operator], operator_mean: 1.029, operator_sd: 0.185, operator_n: 120}
  - {id: 5,  agents: [operator], operator_mean: 0.517, operator_sd: 0.097, operator_n: 120}
  - {id: 6,  agents: [operator], operator_mean: 0.519, operator_sd: 0.090, operator_n: 120}
  - {id: 7,  agents: [cobot, operator], cobot_time: 0.372, operator_mean: 0.338, operator_sd: 0.058, operator_n: 105}
  - {id: 8,  agents: [cobot, operator], cobot_time: 1.100, operator_mean: 0.997, operator_sd: 0.179, operator_n: 75}
  - {id: 9,  agents: [cobot, operator], cobot_time: 0.685, operator_mean: 0.670, operator_sd: 0.099, operator_n: 78}
  - {id: 10, agents: [operator], operator_mean: 0.510, operator_sd: 0.078, operator_n: 120}
  - {id: 11, agents: [cobot], cobot_time: 0.470}
  - {id: 12, agents: [cobot, operator], cobot_time: 0.489, operator_mean: 0.600, operator_sd: null, operator_n: 0}
  - {id: 13, agents: [cobot, operator], cobot_time: 0.271, operator_mean: 0.294, operator_sd: 0.055, operator_n: 5}
  - {id: 14, agents: [cobot, operator], cobot_time: 1.100, operator_mean: 0.980, operator_sd: 0.178, operator_n: 45}
  - {id: 15, agents: [cobot], cobot_time: 0.620}
  - {id: 16, agents: [cobot], cobot_time: 0.333}
  - {id: 17, agents: [cobot], cobot_time: 0.230}
  - {id: 18, agents: [cobot], cobot_time: 0.878}
  - {id: 19, agents: [cobot], cobot_time: 0.809}
  - {id: 20, agents: [cobot], cobot_time: 0.711}
precedence: []   # optional list of [before, after] task-id pairs
