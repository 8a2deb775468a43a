# The paper's literal eq. 2: r = -duration of the assigned task (rest: -rest length).
kind: task_duration
shaping: none               # none | makespan (potential-based, beyond the paper)
