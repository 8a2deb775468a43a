# static_saa: the allocation of common tasks that minimises the sample-average total time
samples: 2000         # folders of the sample average approximation
seed: 20000           # disjoint from eval_seed and training seeds
max_candidates: 256   # with precedence: enumerate allocations up to this many, else local search
