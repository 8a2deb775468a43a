# TorchRL Collector over the batched env (env.num_envs parallel episodes), ε-greedy exploration.
frames_per_batch: 256       # env steps per collected batch (a multiple of env.num_envs)
init_random_frames: 1024    # frames collected before the first gradient update
eps_init: 1.0               # ε at frame 0 (docs/model.md §6, Table II)
eps_end: 0.05               # ε after the anneal, to the end of training
eps_anneal_iterations: 2600 # folders (scenario iterations) over which ε goes linearly from eps_init to eps_end,
eps_anneal_fraction: 0.5    # but at most this fraction of the budget (train.episodes x scenario.iterations folders):
                            # a shortened run (train.episodes=600) still anneals to eps_end, over its first half.
                            # The documented setups are not capped (2600 or 3000 <= 0.5 x 6000; stress 0.5 x 7500)
