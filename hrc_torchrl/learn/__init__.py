"""Learners: the Double DQN components (``dqn``) and the training run's parts, used by
``hrc_torchrl.train``: ``settings`` (the validated training config), ``state`` (counters),
``learner`` (networks, exploration, loss, optimizer), ``validator`` (greedy validation, weight
average), ``checkpointer`` (save / resume / best) and ``checkpoint`` (the file format, loading
a trained policy)."""
