# Operator population model (kind: population, docs/populations.md) with its default parameters,
# from the figures of a recorded campaign (12 operator sessions x 20 folders): operator paces
# 0.66-1.12 of nominal (log-sd ~0.10), folder-to-folder log-sd ~0.08, task-level log-sd within a
# folder ~0.13 (here split into an operator x task profile of 0.05 and noise of 0.12:
# sqrt(0.05^2 + 0.12^2) = 0.13; docs/populations.md §2), about 1 % faster per folder.
# A scenario takes it as its operator_model:
#   defaults: [/population@operator_model: default, _self_]
kind: population
task_means: null          # {task id: minutes}; null: the assembly's operator_mean (a mean, not a median)
task_log_sd: 0.12         # task-level log-sd given the operator: one number, or {task id: log-sd}
sd_operator: 0.10         # log-sd of the operator effect (one operator per episode)
sd_folder: 0.08           # log-sd of the folder (day) effect (one per iteration)
sd_operator_task: 0.05    # log-sd of the operator x task effect (the operator's own task profile)
learning_slope: -0.01     # d log(time) / d folder at experience 0
learning_floor: 0.75      # time after unlimited practice / time at experience 0
experience: [0, 20]       # the operator's experience at the episode's first folder ~ U[low, high]
fatigue: 0.0              # durations x exp(fatigue * stress) at assignment (applied by the env)
interruption_rate: 0.0    # probability that one operator task execution is interrupted (0: none)
interruption_minutes: 1.0 # mean extra minutes of an interruption (exponential)
