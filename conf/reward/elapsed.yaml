# r = -(clock advance since the previous decision); return = -(total completion time).
kind: elapsed
shaping: none               # none | makespan (potential-based, beyond the paper)
