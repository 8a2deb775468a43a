# Simulator settings (the scenario and reward groups hold the model).
num_envs: 32                # parallel episodes in the batched env
obs_mode: paper             # paper (docs/model.md Table I) | extended (adds clocks and progress) | planning (extended + makespan-estimate features) | adaptive, hedged (planning on an online estimate of the operator's pace; docs/populations.md §6)
device: cpu                 # cpu | cuda
log_schedule: false         # record (task, agent, start, end) for Gantt charts
waiting: false              # true: action 0 inside an iteration = wait for the other agent's next completion (docs/waiting.md); false: the paper's MDP
