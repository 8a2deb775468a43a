# TensorDictReplayBuffer on LazyTensorStorage, uniform sampling.
size: 100000
batch_size: 128
