"""Non-learning schedulers and exact solvers."""
