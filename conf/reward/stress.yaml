# eq. 3: base reward - beta (L' - L*) 1{L' >= L*}, on every step.
kind: stress
base: elapsed               # elapsed | task_duration
beta: 100.0
threshold: ${oc.select:scenario.stress.threshold,0.6}
shaping: none               # none | makespan (potential-based, beyond the paper)
