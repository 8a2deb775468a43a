lr: 0.001
max_grad_norm: 10.0         # null disables gradient-norm clipping
updates_per_frame: 0.25     # gradient steps per collected env step
