# TorchRL Collector over the batched env (env.num_envs parallel episodes), ε-greedy exploration.
frames_per_batch: 256       # env steps per collected batch (a multiple of env.num_envs)
init_random_frames: 1024    # frames collected before the first gradient update
eps_init: 1.0               # ε at frame 0 (docs/model.md §6, Table II)
eps_end: 0.05               # ε after the anneal, to the end of training
eps_anneal_iterations: 2600 # folders (scenario iterations) over which ε goes linearly from eps_init to eps_end
