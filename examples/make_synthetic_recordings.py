"""Regenerate ``examples/recorded_synthetic.csv``: SYNTHETIC recorded executions, drawn from the
project's own operator population model (``kind: population`` with its defaults, every operator
recorded from its first folder), never real people's data.

6 operators x 20 folders on the default assembly (``folder``); about 10 % of the operator's
task executions are dropped at random, as real recordings are incomplete.

    python examples/make_synthetic_recordings.py [out.csv]
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from hrc_torchrl.problem.assembly import load_assembly
from hrc_torchrl.problem.operator_models import make_operator_model
from hrc_torchrl.problem.recordings import recordings_from_times, write_recordings

OPERATORS, FOLDERS, MISSING, SEED = 6, 20, 0.10, 2024
MODEL = {"kind": "population", "experience": [0, 0]}


def make(assembly_name: str = "folder", seed: int = SEED):
    asm = load_assembly(assembly_name)
    model = make_operator_model(asm, MODEL)
    gen = torch.Generator().manual_seed(seed)
    times = model.sample((OPERATORS, FOLDERS), gen).double()  # [E, F, T] minutes
    drop = torch.rand(times.shape, generator=gen, dtype=torch.float64) < MISSING
    times[drop] = float("nan")
    return recordings_from_times(asm, times, operators=[f"synthetic-{j + 1}"
                                                        for j in range(OPERATORS)])


def main(out: str | None = None) -> Path:
    path = Path(out or Path(__file__).with_name("recorded_synthetic.csv"))
    rec = make()
    write_recordings(path, rec, comments=[
        "SYNTHETIC task executions drawn from hrc_torchrl's population model (kind: population,",
        f"defaults, experience [0, 0]); {OPERATORS} operators x {FOLDERS} folders, "
        f"~{MISSING:.0%} of the operator's executions dropped; seed {SEED}.",
        "Regenerate: python examples/make_synthetic_recordings.py"])
    print(f"wrote {path}: {rec.summary()}")
    return path


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else None)
