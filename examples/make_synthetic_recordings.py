"""Regenerate ``examples/recorded_synthetic.csv``: SYNTHETIC recorded executions, drawn from the
project's own operator population model (``kind: population`` with its defaults, every operator
recorded from its first folder), never real people's data.

6 operators x 20 folders on the default assembly (``folder``); about 10 % of the operator's
task executions are dropped at random, as real recordings are incomplete.

    python examples/make_synthetic_recordings.py [out.csv]

Recordings of *another* population, to check how the schedulers hold up on operators unlike the
ones their prior describes (docs/populations.md §7): ``--operators`` / ``--folders`` /
``--seed`` and any key of the population block as ``key=value`` (YAML values), e.g.

    python examples/make_synthetic_recordings.py other.csv --operators 60 --seed 7 \\
        sd_operator=0.2 sd_folder=0.12 task_log_sd=0.18 "experience=[0, 60]"
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
import yaml

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.problem.assembly import load_assembly
from hrc_torchrl.problem.operator_models import make_operator_model
from hrc_torchrl.problem.recordings import recordings_from_times, write_recordings

OPERATORS, FOLDERS, MISSING, SEED = 6, 20, 0.10, 2024
MODEL = {"kind": "population", "experience": [0, 0]}


def make(assembly_name: str = "folder", seed: int = SEED, *, operators: int = OPERATORS,
         folders: int = FOLDERS, model: dict | None = None):
    asm = load_assembly(assembly_name)
    model = make_operator_model(asm, {**MODEL, **(model or {})})
    gen = torch.Generator().manual_seed(seed)
    times = model.sample((operators, folders), gen).double()  # [E, F, T] minutes
    drop = torch.rand(times.shape, generator=gen, dtype=torch.float64) < MISSING
    times[drop] = float("nan")
    return recordings_from_times(asm, times, operators=[f"synthetic-{j + 1}"
                                                        for j in range(operators)])


def _model_overrides(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected key=value for the population block, got {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    return out


def main(out: str | None = None, *, operators: int = OPERATORS, folders: int = FOLDERS,
         seed: int = SEED, model: dict | None = None) -> Path:
    path = Path(out or Path(__file__).with_name("recorded_synthetic.csv"))
    rec = make(seed=seed, operators=operators, folders=folders, model=model)
    changed = {k: v for k, v in (model or {}).items() if k != "experience"}
    params = "defaults" if not changed else "defaults but " + ", ".join(
        f"{k}={v}" for k, v in changed.items())
    experience = {**MODEL, **(model or {})}["experience"]
    write_recordings(path, rec, comments=[
        "SYNTHETIC task executions drawn from hrc_torchrl's population model (kind: population,",
        f"{params}, experience [{experience[0]}, {experience[1]}]); {operators} operators x "
        f"{folders} folders, ~{MISSING:.0%} of the operator's executions dropped; seed {seed}.",
        "Regenerate: python examples/make_synthetic_recordings.py" + _args_text(
            out, operators, folders, seed, model)])
    print(f"wrote {path}: {rec.summary()}")
    return path


def _args_text(out, operators, folders, seed, model) -> str:
    if (operators, folders, seed, model) == (OPERATORS, FOLDERS, SEED, None):
        return ""
    parts = [str(out)] if out else []
    parts += [f"--operators {operators}", f"--folders {folders}", f"--seed {seed}"]
    parts += [f"'{k}={v}'" for k, v in (model or {}).items()]
    return " " + " ".join(parts)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default=None)
    ap.add_argument("--operators", type=int, default=OPERATORS)
    ap.add_argument("--folders", type=int, default=FOLDERS)
    ap.add_argument("--seed", type=int, default=SEED)
    ap.add_argument("model", nargs="*", metavar="key=value",
                    help="population block keys (docs/populations.md §2)")
    args = ap.parse_intermixed_args()
    if args.out is not None and "=" in args.out:  # no file named: the first word is a key=value
        args.model, args.out = [args.out, *args.model], None
    if args.operators < 1 or args.folders < 1:
        raise SystemExit(f"error: --operators and --folders must be positive, got "
                         f"{args.operators} and {args.folders}")
    try:
        main(args.out, operators=args.operators, folders=args.folders, seed=args.seed,
             model=_model_overrides(args.model) or None)
    except ConfigError as exc:  # a bad key or value of the population block: one line, exit 2
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
