# The scenario's own reward (scenario.default_reward): `stress` for the stress scenario, `elapsed`
# otherwise. Choose reward=elapsed|task_duration|stress to override.
kind: ${scenario.default_reward}
base: elapsed
beta: 100.0
threshold: ${oc.select:scenario.stress.threshold,0.6}
shaping: none               # none | makespan (potential-based, beyond the paper)
