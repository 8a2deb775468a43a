"""Comparison across runs (hrc_torchrl.compare) against numbers computed by hand from the result
files, and the evaluation's offline W&B run (summary table, figures)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from hrc_torchrl import compare as cmp
from hrc_torchrl.config import compose_config
from hrc_torchrl.evaluate import evaluate

SCHEDULERS = ("static", "dispatch", "random")
EVAL_SEEDS = (10000, 10001)
SMALL = ["scenario=high_variance", "episodes=30", "schedulers=[static,dispatch,random]",
         "bootstrap.resamples=200", "scheduler.dispatch.samples=2000", "output.gantt=[static]"]


@pytest.fixture(scope="module")
def eval_runs(tmp_path_factory) -> list[Path]:
    """Two evaluations of the same schedulers on two evaluation seeds; the second also logs to
    an offline W&B run."""
    root = tmp_path_factory.mktemp("evals")
    dirs = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WANDB_MODE", "offline")
        mp.delenv("WANDB_API_KEY", raising=False)
        for i, seed in enumerate(EVAL_SEEDS):
            logger = "logger=none" if i == 0 else "logger=wandb"
            cfg = compose_config([*SMALL, f"eval_seed={seed}", logger], config_name="evaluate")
            out = root / "multirun" / str(i)
            evaluate(cfg, out, log=lambda s: None)
            dirs.append(out)
    return dirs


def _episodes(run_dir: Path, scheduler: str) -> list[float]:
    with open(run_dir / "episodes.csv", newline="") as f:
        return [float(r["total_time"]) for r in csv.DictReader(f) if r["scheduler"] == scheduler]


def _by_key(rows) -> dict:
    assert len({(r.scenario, r.scheduler, r.source) for r in rows}) == len(rows)  # one assembly
    return {(r.scenario, r.scheduler, r.source): r for r in rows}


def test_table_matches_hand_computed_statistics(eval_runs: list[Path]) -> None:
    # the multirun directory above both runs is searched recursively
    records = cmp.load_records([eval_runs[0].parent])
    assert len({r.path for r in records}) == 2
    rows = _by_key(cmp.compare(records))
    assert set(rows) == {("high_variance", s, "evaluate") for s in SCHEDULERS}
    t975_df1 = math.tan(math.pi * (0.975 - 0.5))  # Student t quantile 0.975 with 1 degree of freedom
    for s in SCHEDULERS:
        run_means = [json.loads((d / "results.json").read_text())["stats"][s]["total_time"]["mean"]
                     for d in eval_runs]
        row = rows[("high_variance", s, "evaluate")]
        assert row.runs == 2 and row.seeds == ["e10000", "e10001"]
        m = (run_means[0] + run_means[1]) / 2
        sd = abs(run_means[0] - run_means[1]) / math.sqrt(2)  # sample sd (ddof=1) of two values
        half = t975_df1 * sd / math.sqrt(2)
        assert row.mean == pytest.approx(m, abs=1e-12)
        assert row.std == pytest.approx(sd, abs=1e-12)
        assert row.ci_low == pytest.approx(m - half, abs=1e-9)
        assert row.ci_high == pytest.approx(m + half, abs=1e-9)
        # IQM over the 60 pooled episodes: drop the 15 smallest and 15 largest
        pooled = sorted(_episodes(eval_runs[0], s) + _episodes(eval_runs[1], s))
        assert len(pooled) == 60 and row.episodes == 60 and row.basis == "episodes"
        assert row.iqm == pytest.approx(np.mean(pooled[15:45]), abs=1e-9)
        assert row.p95 == pytest.approx(np.percentile(pooled, 95), abs=1e-9)
        assert row.steps_above_share is None and row.rests_mean is None  # setup 1
    assert not any(r.notes for r in rows.values())
    # static is the best fixed schedule; random is far worse
    assert rows[("high_variance", "random", "evaluate")].mean > \
        rows[("high_variance", "static", "evaluate")].mean


def test_cli_writes_table_csv_and_figure(eval_runs: list[Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "cmp"
    assert cmp.main([str(d) for d in eval_runs] + ["--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| high_variance | folder | static | evaluate | 2 |" in printed
    md = (out / "compare.md").read_text()
    assert md.startswith("| scenario | assembly | scheduler | source | runs | mean [95% CI] |")
    with open(out / "compare.csv", newline="") as f:
        table = {r["scheduler"]: r for r in csv.DictReader(f)}
    assert set(table) == set(SCHEDULERS)
    rows = _by_key(cmp.compare(cmp.load_records(eval_runs)))
    for s in SCHEDULERS:
        r = rows[("high_variance", s, "evaluate")]
        assert float(table[s]["mean"]) == r.mean and float(table[s]["ci_low"]) == r.ci_low
        assert float(table[s]["iqm"]) == r.iqm and table[s]["basis"] == "episodes"
        assert table[s]["runs"] == "2" and table[s]["seeds"] == "e10000 e10001"
        assert table[s]["assembly"] == "folder" and len(table[s]["assembly_hash"]) == 12
        assert f"| high_variance | folder | {s} | evaluate | 2 | {r.mean:.3f} [{r.ci_low:.3f}, " \
               f"{r.ci_high:.3f}] | {r.iqm:.3f} | {r.p95:.3f} | episodes |" in md
    with open(out / "compare_runs.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 2 * len(SCHEDULERS)
    png = (out / "compare.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_single_run_has_no_interval(eval_runs: list[Path]) -> None:
    rows = cmp.compare(cmp.load_records([eval_runs[0] / "results.json"]))
    assert all(r.runs == 1 and r.ci_low is None and r.std is None for r in rows)
    static = _by_key(rows)[("high_variance", "static", "evaluate")]
    stats = json.loads((eval_runs[0] / "results.json").read_text())["stats"]["static"]
    assert static.mean == stats["total_time"]["mean"]
    assert "(n=1, no CI)" in cmp.markdown_table(rows)


def _fake_training_run(d: Path, seed: int, mean: float, scenario: str = "high_variance",
                       assembly: dict | None = None) -> Path:
    d.mkdir(parents=True)
    summary = {
        "scenario": scenario, "seed": seed, "episodes_evaluated": 16, "eval_seed": 1000003,
        "eval_total_time_mean": mean, "eval_total_time_p95": mean + 0.5,
        "eval_steps_above_share": 0.25, "eval_rests_mean": 3.0}
    if assembly is not None:
        summary["assembly"] = assembly
    (d / "eval_summary.json").write_text(json.dumps(summary))
    return d


def _copy_run(src: Path, dst: Path, assembly) -> Path:
    """A copy of an evaluation run whose results.json records ``assembly`` (``...``: none)."""
    dst.mkdir(parents=True)
    res = json.loads((src / "results.json").read_text())
    if assembly is ...:
        del res["meta"]["assembly"]
    else:
        res["meta"]["assembly"] = assembly
    (dst / "results.json").write_text(json.dumps(res))
    (dst / "episodes.csv").write_bytes((src / "episodes.csv").read_bytes())
    return dst


SIX = {"name": "six", "hash": "0123456789ab", "num_tasks": 6}


def test_runs_of_different_assemblies_are_never_pooled(eval_runs: list[Path],
                                                       tmp_path: Path) -> None:
    folder = json.loads((eval_runs[0] / "results.json").read_text())["meta"]["assembly"]
    assert folder["name"] == "folder" and len(folder["hash"]) == 12
    _copy_run(eval_runs[0], tmp_path / "six", SIX)
    _copy_run(eval_runs[0], tmp_path / "old", ...)  # written before runs recorded the assembly
    _fake_training_run(tmp_path / "train_six", 0, 5.0, assembly=SIX)
    _fake_training_run(tmp_path / "train_old", 1, 9.0)
    records = cmp.load_records([eval_runs[0], eval_runs[1], tmp_path])
    rows = {(r.scenario, r.assembly, r.scheduler, r.source): r for r in cmp.compare(records)}
    for s in SCHEDULERS:
        assert rows[("high_variance", "folder", s, "evaluate")].runs == 2  # the two real runs
        assert rows[("high_variance", "six", s, "evaluate")].runs == 1
        assert rows[("high_variance", "unknown", s, "evaluate")].runs == 1
        assert rows[("high_variance", "six", s, "evaluate")].assembly_hash == SIX["hash"]
        assert rows[("high_variance", "unknown", s, "evaluate")].assembly_hash is None
    assert rows[("high_variance", "six", "rl", "train")].mean == 5.0  # read from eval_summary.json
    assert rows[("high_variance", "unknown", "rl", "train")].mean == 9.0
    md = cmp.markdown_table(list(rows.values()))
    assert "| high_variance | six | static | evaluate | 1 |" in md
    assert "| high_variance | folder | static | evaluate | 2 |" in md
    # the known assemblies come first, the unrecorded one last
    order = [r.assembly for r in cmp.compare(records) if r.scheduler == "static"]
    assert order == ["folder", "six", "unknown"]


def test_assemblies_sharing_a_name_are_told_apart_by_hash(eval_runs: list[Path],
                                                          tmp_path: Path) -> None:
    other = {"name": "folder", "hash": "ffffffffffff", "num_tasks": 20}
    _copy_run(eval_runs[0], tmp_path / "edited", other)
    rows = cmp.compare(cmp.load_records([eval_runs[0], tmp_path / "edited"]))
    labels = {r.assembly for r in rows}
    real = json.loads((eval_runs[0] / "results.json").read_text())["meta"]["assembly"]["hash"]
    assert labels == {f"folder ({real})", "folder (ffffffffffff)"}
    assert all(r.runs == 1 for r in rows)


def test_training_summaries_are_rl_from_training(tmp_path: Path, eval_runs: list[Path]) -> None:
    means = [6.0, 6.2, 6.4, 9.0]
    for i, m in enumerate(means):
        _fake_training_run(tmp_path / "multirun" / f"{i}-high_variance-s{i}", i, m)
    rows = _by_key(cmp.compare(cmp.load_records([tmp_path / "multirun", eval_runs[0]])))
    rl = rows[("high_variance", "rl", "train")]
    assert rl.runs == 4 and rl.seeds == ["s0", "s1", "s2", "s3"] and rl.basis == "runs"
    assert rl.mean == pytest.approx(np.mean(means))
    assert rl.iqm == pytest.approx((6.2 + 6.4) / 2)  # the middle half of the four run means
    assert rl.p95 == pytest.approx(np.mean(means) + 0.5)  # mean of the runs' own p95
    assert rl.steps_above_share is None  # setup 1: no stress columns
    assert ("high_variance", "static", "evaluate") in rows


def test_stress_columns(tmp_path: Path) -> None:
    cfg = compose_config(["scenario=stress", "episodes=10", "schedulers=[static,static_rest]",
                          "logger=none", "bootstrap.resamples=100", "output.figures=false"],
                         config_name="evaluate")
    res = evaluate(cfg, tmp_path / "stress", log=lambda s: None)
    _fake_training_run(tmp_path / "train", 0, 100.0, scenario="stress")
    rows = cmp.compare(cmp.load_records([tmp_path]))
    by = _by_key(rows)
    rest = by[("stress", "static_rest", "evaluate")]
    st = res["stats"]["static_rest"]
    assert rest.steps_above_share == pytest.approx(st["steps_above_threshold"]["share"])
    assert rest.rests_mean == pytest.approx(st["num_rests"]["mean"]) and rest.rests_mean > 0
    assert by[("stress", "rl", "train")].rests_mean == 3.0
    md = cmp.markdown_table(rows)
    assert "steps ≥ Λ*" in md and f"{100 * rest.steps_above_share:.1f}%" in md


def test_clear_errors(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty" / "wandb").mkdir(parents=True)
    with pytest.raises(cmp.CompareError, match=r"no results\.json .* or eval_summary\.json"):
        cmp.load_records([tmp_path / "empty"])
    with pytest.raises(cmp.CompareError, match="no such file or directory"):
        cmp.load_records([tmp_path / "missing"])
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.json").write_text("{not json")
    with pytest.raises(cmp.CompareError, match="cannot read it as JSON"):
        cmp.load_records([bad])
    assert cmp.main([str(tmp_path / "empty")]) == 2
    assert "error:" in capsys.readouterr().err


def test_evaluation_logs_table_and_figures_to_offline_wandb(eval_runs: list[Path]) -> None:
    assert not (eval_runs[0] / "wandb").exists()  # logger=none
    runs = list((eval_runs[1] / "wandb").glob("offline-run-*"))
    assert len(runs) == 1
    tables = list((runs[0] / "files" / "media" / "table").glob("summary_table_*.table.json"))
    assert len(tables) == 1
    table = json.loads(tables[0].read_text())
    assert table["columns"][:3] == ["scheduler", "n", "mean"]
    stats = json.loads((eval_runs[1] / "results.json").read_text())["stats"]
    logged = {row[0]: row for row in table["data"]}
    assert set(logged) == set(SCHEDULERS)
    for s in SCHEDULERS:
        assert logged[s][1] == 30
        assert logged[s][2] == pytest.approx(stats[s]["total_time"]["mean"])
    images = {p.name.split("_0_")[0] for p in
              (runs[0] / "files" / "media" / "images" / "figures").glob("*.png")}
    assert images == {"boxplot_total_time", "gantt_static"}
    record = b"".join(p.read_bytes() for p in runs[0].glob("run-*.wandb"))
    # run name (scenario, eval seed), the table key and the full config
    for token in (b"high_variance-eval-e10001-", b"summary_table", b"static_saa"):
        assert token in record


def test_evaluation_logger_config_is_validated() -> None:
    from hrc_torchrl.errors import ConfigError
    from hrc_torchrl.evaluation.settings import validate

    with pytest.raises(ConfigError, match="logger.backend: expected one of"):
        validate(compose_config(["logger.backend=tensorboard"], config_name="evaluate"))
    with pytest.raises(ConfigError, match=r"logger.mode: expected one of \[.offline., .online., "
                                          r".disabled.\], got .shared."):
        validate(compose_config(["logger.mode=shared"], config_name="evaluate"))
    cfg = compose_config(["scenario=stress"], config_name="evaluate")
    assert (cfg.logger.backend, cfg.logger.mode, cfg.logger.job_type) == ("wandb", "offline", "eval")
    assert cfg.logger.group == "stress" and list(cfg.logger.tags) == ["eval", "stress", "stress"]
    assert compose_config(["logger=none"], config_name="evaluate").logger.backend == "none"
