"""``python -m hrc_torchrl.export checkpoint=<run dir or .pt> format=onnx|torchscript [out=...]``:
write a trained greedy policy as a self-contained ONNX or TorchScript file plus a JSON sidecar
(observation layout, actions, assembly), verified against the checkpoint before anything is
written. The logic lives in :mod:`hrc_torchrl.live.export`; docs/export.md describes the files.
"""

from __future__ import annotations

import sys

from hrc_torchrl.live.export import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
