"""Learners: Double DQN components, checkpoints, evaluation rollouts."""
