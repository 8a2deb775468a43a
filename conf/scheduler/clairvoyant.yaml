# clairvoyant: the per-folder optimum with the operator times known (a bound, setup 1)
time_limit_s: 10.0    # per folder, CP-SAT path only (precedence / many common tasks)
