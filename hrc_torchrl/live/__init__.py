"""Using trained schedulers outside the simulator: :mod:`hrc_torchrl.live.export` writes a
trained greedy policy as a self-contained ONNX or TorchScript file with a JSON sidecar."""
