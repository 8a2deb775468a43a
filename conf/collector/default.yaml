# TorchRL Collector over the batched env (env.num_envs parallel episodes).
frames_per_batch: 256       # env steps per collected batch (a multiple of env.num_envs)
init_random_frames: 1024    # frames collected before the first gradient update
