"""Replay of recorded folders (docs/populations.md §5): episodes, imputation, the CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.evaluation.replay import replay_folders
from hrc_torchrl.problem.recordings import parse_recordings

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "recorded_synthetic.csv"


def _rows(text: str) -> str:
    return "operator,folder,task,duration_min,agent\n" + text


def test_setup1_one_episode_per_folder_in_recorded_order(folder_assembly) -> None:
    # B's rows come first in the file: B is the first operator; A's folders 7 then 2 -> 2, 7
    text = _rows("B,0,1,0.60,operator\nA,7,1,0.40,operator\nA,2,1,0.50,operator\n"
                 "A,2,4,1.10,operator\nA,7,11,0.45,cobot\n")
    rec = parse_recordings(text, folder_assembly)
    fallback = [float(i + 1) for i in range(folder_assembly.num_tasks)]
    r = replay_folders(rec, 1, fallback)
    assert r.episodes == (("B", (0,)), ("A", (2,)), ("A", (7,)))
    assert r.times.shape == (3, 1, folder_assembly.num_tasks)
    ix = {t: folder_assembly.index_of(t) for t in (1, 4, 2, 11)}
    t = r.times[:, 0].double()
    # recorded values are kept
    assert float(t[0, ix[1]]) == pytest.approx(0.60)
    assert float(t[1, ix[1]]) == pytest.approx(0.50) and float(t[1, ix[4]]) == pytest.approx(1.10)
    assert float(t[2, ix[1]]) == pytest.approx(0.40)
    # own mean: A's task 4 in folder 7 from A's folder 2
    assert float(t[2, ix[4]]) == pytest.approx(1.10)
    # population mean: B never did task 4 -> every operator's recorded mean (A's 1.10)
    assert float(t[0, ix[4]]) == pytest.approx(1.10)
    # model: nobody recorded task 2 -> the fallback (index + 1)
    assert float(t[0, ix[2]]) == pytest.approx(ix[2] + 1.0)
    # a cobot-only task stays NaN (the operator cannot do it)
    assert math.isnan(float(t[0, folder_assembly.index_of(15)]))
    k = len(folder_assembly.operator_tasks)
    assert r.entries == 3 * k
    assert r.num_imputed == 3 * k - 4  # four operator executions recorded
    # B0: task 4 from the population; A7: task 4 from A's own folder 2; the other 11 missing
    # entries of each folder (task 11 of A7 included: the cobot did it) from the model
    assert r.imputed == {"own": 1, "population": 1, "model": 33}
    info = r.info()
    assert info["imputed"] == r.num_imputed and info["episodes"] == 3


def test_shift_blocks_of_consecutive_folders(folder_assembly) -> None:
    rows = "".join(f"A,{f},1,0.5,operator\n" for f in range(7))
    rows += "".join(f"B,{f},1,0.5,operator\n" for f in (0, 3, 9))
    rec = parse_recordings(_rows(rows), folder_assembly)
    r = replay_folders(rec, 3, [1.0] * folder_assembly.num_tasks)
    assert r.episodes == (("A", (0, 1, 2)), ("A", (3, 4, 5)), ("B", (0, 3, 9)))
    assert r.left_out == 1  # A's folder 6
    assert r.times.shape == (3, 3, folder_assembly.num_tasks)
    with pytest.raises(ConfigError, match="no operator with 10 recorded folders"):
        replay_folders(rec, 10, [1.0] * folder_assembly.num_tasks)


def test_draw_imputation_takes_recorded_durations(folder_assembly) -> None:
    # A records task 4 in three folders and misses it in two; B never records task 4; nobody
    # records task 2
    rows = "".join(f"A,{f},4,{d},operator\n" for f, d in ((0, 1.0), (1, 1.2), (2, 1.4)))
    rows += "A,3,1,0.5,operator\nA,4,1,0.5,operator\nB,0,1,0.6,operator\nB,1,1,0.6,operator\n"
    rec = parse_recordings(_rows(rows), folder_assembly)
    fallback = [float(i + 1) for i in range(folder_assembly.num_tasks)]
    mean = replay_folders(rec, 1, fallback)
    k4, k2 = folder_assembly.index_of(4), folder_assembly.index_of(2)
    recorded = {1.0, 1.2, 1.4}
    seen = set()
    for seed in range(12):
        r = replay_folders(rec, 1, fallback, imputation="draw", seed=seed)
        assert r.imputed == mean.imputed and r.imputation == "draw"
        t = r.times[:, 0].double()
        # recorded entries are kept, as with the mean
        assert torch.equal(torch.isfinite(t), torch.isfinite(mean.times[:, 0].double()))
        assert [round(float(x), 6) for x in t[:3, k4]] == [1.0, 1.2, 1.4]
        # A's folders 3 and 4, and B's folders (from every operator's: only A's), draw task 4
        # from A's recorded values; nobody's task 2 is the model's expected duration
        drawn = {round(float(x), 6) for x in t[3:, k4]}
        assert drawn <= recorded
        seen |= drawn
        assert torch.all(t[:, k2] == k2 + 1.0)
        again = replay_folders(rec, 1, fallback, imputation="draw", seed=seed)
        assert torch.equal(again.times.nan_to_num(-1), r.times.nan_to_num(-1))
    assert seen == recorded  # 12 seeds x 4 draws reach every recorded value
    assert float(mean.times[3, 0, k4]) == pytest.approx(1.2)  # the mean, for comparison
    assert r.info()["imputation_mode"] == "draw" and "draw" in r.info()["imputation"]
    with pytest.raises(ConfigError, match=r"replay_imputation: expected one of \['mean', 'draw'\]"):
        replay_folders(rec, 1, fallback, imputation="median")


def test_bad_imputation_is_refused_at_start_up() -> None:
    from hrc_torchrl.config import compose_config
    from hrc_torchrl.evaluation.settings import EvalSettings

    cfg = compose_config(["scenario=population", "replay_imputation=median"],
                         config_name="evaluate")
    with pytest.raises(ConfigError, match=r"replay_imputation: expected one of \['mean', "
                                          r"'draw'\], got 'median'"):
        EvalSettings.from_cfg(cfg)


def test_shipped_example_replays_with_imputation(folder_assembly) -> None:
    from hrc_torchrl.problem.recordings import load_recordings

    rec = load_recordings(EXAMPLE, folder_assembly)
    r = replay_folders(rec, 1, [1.0] * folder_assembly.num_tasks)
    missing = int(np.isnan(rec.operator_times()[:, :, list(folder_assembly.operator_tasks)]
                           .numpy()).sum())
    assert r.num_episodes == 120 and r.num_imputed == missing > 0
    assert r.imputed["own"] == r.num_imputed  # every operator recorded every task somewhere
    assert torch.isfinite(r.times[:, :, list(folder_assembly.operator_tasks)]).all()
    r10 = replay_folders(rec, 10, [1.0] * folder_assembly.num_tasks)
    assert r10.num_episodes == 12 and r10.left_out == 0


IMPUTATIONS = ("mean", "draw")


@pytest.fixture(scope="module")
def replays(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """``python -m hrc_torchrl.evaluate ... replay=<example>`` with each imputation, in one
    interpreter (tests/cli_batch.py): imputation -> (result, run dir)."""
    from cli_batch import run_cli_batch

    root = tmp_path_factory.mktemp("replay")
    runs = [root / m / "run" for m in IMPUTATIONS]
    procs = run_cli_batch(
        "hrc_torchrl.evaluate",
        [["logger=none", "output.figures=false", f"hydra.run.dir={run}", "scenario=population",
          f"replay={EXAMPLE}", "schedulers=[static,dispatch,dispatch_adaptive,clairvoyant]",
          "paired_with=[dispatch,dispatch_adaptive]", f"replay_imputation={m}"]
         for m, run in zip(IMPUTATIONS, runs, strict=True)],
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    return {m: (p, run) for m, p, run in zip(IMPUTATIONS, procs, runs, strict=True)}


@pytest.mark.parametrize("imputation", IMPUTATIONS)
def test_cli_replay_runs_every_scheduler_on_the_recorded_folders(replays,
                                                                 imputation: str) -> None:
    p, run = replays[imputation]
    assert p.returncode == 0, p.stderr
    res = json.loads((run / "results.json").read_text())
    rep = res["meta"]["replay"]
    assert rep["episodes"] == 120 and rep["imputed"] == 173 and rep["entries"] == 120 * 13
    assert rep["imputation_mode"] == imputation
    assert res["stats"]["dispatch"]["total_time"]["n"] == 120
    assert "vs_dispatch_adaptive" in res["stats"]["dispatch"]
    assert f"173 of 1560 operator entries imputed ({imputation}: own 173," in p.stdout
    episodes = (run / "episodes.csv").read_text().splitlines()
    assert len(episodes) == 1 + 4 * 120


BAD_FILES = [
    ("operator,folder,task,duration_min\na,0,99,1.0\n", "unknown task id 99"),
    ("operator,folder,task,duration_min\na,0,1,-1.0\n", "column duration_min"),
    (None, "file not found"),
]


@pytest.fixture(scope="module")
def bad_replays(tmp_path_factory) -> list[tuple[subprocess.CompletedProcess, Path]]:
    """``python -m hrc_torchrl.evaluate ... replay=<file>`` for each of ``BAD_FILES`` (``None``:
    a file that does not exist), in one interpreter (tests/cli_batch.py); (result, run dir)."""
    from cli_batch import run_cli_batch

    root = tmp_path_factory.mktemp("bad_replay")
    argvs, runs = [], []
    for k, (content, _) in enumerate(BAD_FILES):
        path = root / f"bad{k}.csv"
        if content is not None:
            path.write_text(content)
        runs.append(root / f"run{k}")
        argvs.append(["logger=none", "output.figures=false", f"hydra.run.dir={runs[-1]}",
                      "scenario=population", f"replay={path}"])
    procs = run_cli_batch("hrc_torchrl.evaluate", argvs, cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    return list(zip(procs, runs, strict=True))


@pytest.mark.parametrize("case", range(len(BAD_FILES)), ids=[n for _, n in BAD_FILES])
def test_cli_bad_replay_file_exit_2_nothing_written(bad_replays, case: int) -> None:
    p, run = bad_replays[case]
    needle = BAD_FILES[case][1]
    assert p.returncode == 2, p.stderr[-2000:]
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: replay:") and needle in lines[0]
    assert not run.exists()
