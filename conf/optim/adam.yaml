lr: 0.001
lr_end: null                # null: constant lr; a number: linear decay from lr to lr_end over train.episodes
max_grad_norm: 10.0         # null disables gradient-norm clipping
updates_per_frame: 0.25     # gradient steps per collected env step
