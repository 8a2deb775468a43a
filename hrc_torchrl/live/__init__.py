"""Using schedulers outside the simulator.

- :mod:`hrc_torchrl.live.session`: live sessions (one cell's state in a one-env
  ``HRCSchedulingEnv``, its events, the scheduler's decisions) and the journalled service;
- :mod:`hrc_torchrl.live.app`: their HTTP API and status page (``python -m hrc_torchrl.serve``);
- :mod:`hrc_torchrl.live.cell`: a simulated cell driving a session (``python -m
  hrc_torchrl.live_sim``);
- :mod:`hrc_torchrl.live.export`: a trained greedy policy as a self-contained ONNX or
  TorchScript file with a JSON sidecar (``python -m hrc_torchrl.export``).
"""
