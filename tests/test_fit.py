"""python -m hrc_torchrl.fit: data drawn from known parameters are fitted back within stated
tolerances; the written block loads as the scenario's operator model; bad input exits 2 with one
line and writes nothing."""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from hrc_torchrl.fit import FitError, fit_population, main
from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import PopulationTimeModel, make_operator_model
from hrc_torchrl.problem.recordings import recordings_from_times, write_recordings

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "recorded_synthetic.csv"


def _truth(asm: Assembly) -> dict:
    """Known parameters, away from the defaults: per-task means 1.1 x nominal and log-sds
    0.10..0.16, a larger operator and a smaller folder spread, a steeper learning slope, no
    operator x task term."""
    ids = [asm.tasks[i].id for i in asm.operator_tasks]
    return {"kind": "population", "experience": [0, 0], "sd_operator": 0.12, "sd_folder": 0.06,
            "sd_operator_task": 0.0, "learning_slope": -0.015, "learning_floor": 0.75,
            "task_means": {t: 1.1 * asm.tasks[asm.index_of(t)].operator_mean for t in ids},
            "task_log_sd": {t: 0.10 + 0.005 * j for j, t in enumerate(ids)}}


def _draw(asm: Assembly, cfg: dict, operators: int, folders: int, seed: int, missing=0.1):
    model = make_operator_model(asm, cfg)
    gen = torch.Generator().manual_seed(seed)
    t = model.sample((operators, folders), gen).double()
    t[torch.rand(t.shape, generator=gen, dtype=torch.float64) < missing] = math.nan
    return recordings_from_times(asm, t)


def test_round_trip_recovers_known_parameters(folder_assembly: Assembly) -> None:
    """24 operators x 15 folders, 10 % missing (~4200 rows). Tolerances are ~3 sampling sd of
    each estimator (measured over 20 seeds at 40 x 20: sd_operator 0.013, sd_folder 0.003,
    slope 0.0009, mean log-sd 0.0008, mean level 1.3 %), scaled to this size."""
    truth = _truth(folder_assembly)
    rec = _draw(folder_assembly, truth, 24, 15, seed=7)
    assert 4000 < rec.num_rows < 4400
    fit = fit_population(rec, bootstrap=100, seed=0)
    assert fit.sd_operator == pytest.approx(0.12, abs=0.045)
    assert fit.sd_folder == pytest.approx(0.06, abs=0.012)
    assert fit.learning_slope == pytest.approx(-0.015, abs=0.004)
    ids = fit.task_ids
    assert ids == [folder_assembly.tasks[i].id for i in folder_assembly.operator_tasks]
    sd_true = np.array([truth["task_log_sd"][t] for t in ids])
    mean_true = np.array([truth["task_means"][t] for t in ids])
    np.testing.assert_allclose(fit.task_log_sd, sd_true, atol=0.02)
    # the task means share the operator-level error (~ sd_operator / sqrt(24) ~ 2.5 %)
    np.testing.assert_allclose(fit.task_means, mean_true, rtol=0.08)
    assert fit.sd_operator_task < 0.02  # none in the truth (measured: 0.005 +- 0.005)
    ratio = fit.task_means / mean_true
    assert float(ratio.std()) < 0.02  # the task-specific part is much smaller
    for name, true in (("sd_operator", 0.12), ("sd_folder", 0.06), ("learning_slope", -0.015)):
        lo, hi = fit.intervals[name]
        assert lo <= true <= hi, (name, lo, hi)
    assert (fit.task_log_sd_ci[:, 0] <= fit.task_log_sd).all()
    assert (fit.task_log_sd <= fit.task_log_sd_ci[:, 1]).all()
    # the block loads back as the model, with the fitted values
    model = make_operator_model(folder_assembly, fit.to_cfg())
    assert isinstance(model, PopulationTimeModel)
    assert model.sd_folder == pytest.approx(fit.sd_folder, rel=1e-5)
    assert model.experience == (0.0, 15.0)


def test_round_trip_recovers_the_operator_task_profiles(folder_assembly: Assembly) -> None:
    """With operator x task effects of log-sd 0.08 the fit recovers that spread (measured over
    12 seeds at this size: 0.078 +- 0.003) and keeps the task-level log-sd apart from it (the
    mean log-sd 0.130 +- 0.002, as without the term), with a bootstrap interval around it."""
    truth = {**_truth(folder_assembly), "sd_operator_task": 0.08}
    fit = fit_population(_draw(folder_assembly, truth, 24, 15, seed=7), bootstrap=60, seed=0)
    assert fit.sd_operator_task == pytest.approx(0.08, abs=0.012)
    assert float(np.mean(fit.task_log_sd)) == pytest.approx(0.13, abs=0.007)
    assert fit.sd_operator == pytest.approx(0.12, abs=0.045)
    assert fit.sd_folder == pytest.approx(0.06, abs=0.012)
    lo, hi = fit.intervals["sd_operator_task"]
    assert lo < fit.sd_operator_task < hi and lo > 0.05
    assert fit.to_cfg()["sd_operator_task"] == pytest.approx(fit.sd_operator_task, rel=1e-5)


def test_no_learning_and_no_operator_spread_fit_to_zero(folder_assembly: Assembly) -> None:
    cfg = {"kind": "population", "experience": [0, 0], "learning_slope": 0.0,
           "sd_operator": 0.0}
    fit = fit_population(_draw(folder_assembly, cfg, 20, 10, seed=3), bootstrap=0)
    assert fit.learning_slope == pytest.approx(0.0, abs=0.003)
    assert fit.sd_operator < 0.03
    assert fit.sd_folder == pytest.approx(0.08, abs=0.012)
    assert fit.intervals == {} and fit.task_mean_ci is None


def _interrupted(asm: Assembly) -> dict:
    return {**_truth(asm), "interruption_rate": 0.03, "interruption_minutes": 1.0}


def test_round_trip_recovers_interruptions(folder_assembly: Assembly) -> None:
    """3 % of executions interrupted, 1 min on average, on the round trip's draw (~4200 rows):
    step 7 recovers the rate and the mean delay (measured over 12 seeds at this size: 0.0285 +-
    0.0034 and 0.99 +- 0.07), and the log-normal part as if there were none (mean task log-sd
    0.131 +- 0.002 against 0.1325), with intervals around the truth. Without step 7 the
    interruptions go into the task-level log-sd (about 0.21) and the task means (+3 %)."""
    truth = _interrupted(folder_assembly)
    rec = _draw(folder_assembly, truth, 24, 15, seed=7)
    fit = fit_population(rec, bootstrap=60, seed=0)
    assert fit.interruption_test.verdict == "kept" and fit.interruption_test.lr > 1000
    assert fit.interruption_rate == pytest.approx(0.03, abs=0.01)
    assert fit.interruption_minutes == pytest.approx(1.0, abs=0.21)
    for name, true in (("interruption_rate", 0.03), ("interruption_minutes", 1.0)):
        lo, hi = fit.intervals[name]
        assert lo <= true <= hi, (name, lo, hi)
    mean_sd = float(np.mean([truth["task_log_sd"][t] for t in fit.task_ids]))
    assert float(np.mean(fit.task_log_sd)) == pytest.approx(mean_sd, abs=0.007)
    assert fit.sd_folder == pytest.approx(0.06, abs=0.012)
    assert fit.learning_slope == pytest.approx(-0.015, abs=0.004)
    mean_true = np.array([truth["task_means"][t] for t in fit.task_ids])
    np.testing.assert_allclose(fit.task_means, mean_true, rtol=0.08)
    model = make_operator_model(folder_assembly, fit.to_cfg())
    assert model.interruption_rate == pytest.approx(fit.interruption_rate, rel=1e-5)
    assert model.interruption_minutes == pytest.approx(fit.interruption_minutes, rel=1e-5)
    plain = fit_population(rec, bootstrap=0, interruptions=False)
    assert plain.interruption_test is None and plain.interruption_rate == 0.0
    assert float(np.mean(plain.task_log_sd)) > 0.18
    assert float(np.mean(plain.task_means / fit.task_means)) > 1.02


@pytest.mark.parametrize("seed", range(4))
def test_no_interruptions_are_none_kept(folder_assembly: Assembly, seed: int) -> None:
    """Data without interruptions: step 7 keeps none (none in the 90 data sets of
    ``benchmarks/fit_accuracy.py`` in docs/populations.md §3, 6-40 operators), nor here on the
    defaults and the round trip's truth, and the fit is then exactly the fit without step 7."""
    for cfg, size in (({"kind": "population", "experience": [0, 0]}, (40, 20)),
                      (_truth(folder_assembly), (24, 15))):
        rec = _draw(folder_assembly, cfg, *size, seed=100 + seed)
        fit = fit_population(rec, bootstrap=0)
        assert fit.interruption_test.verdict in ("weak", "small"), fit.interruption_test
        assert fit.interruption_rate == 0.0
        assert fit.to_cfg() == fit_population(rec, bootstrap=0, interruptions=False).to_cfg()


def test_interruption_e_step_matches_direct_integration() -> None:
    """The E-step's quadrature (in the base's standard-normal variable) against adaptive
    integration over the base duration ``b`` in (0, d): the posterior probability of an
    interruption, its expected delay and the mixture's mean and variance of ``log b``."""
    from scipy import integrate, stats

    from hrc_torchrl.fit import _mixture

    mu = np.array([-0.7, -0.7, -0.7, -0.7, 0.0])
    s = np.array([0.12, 0.12, 0.12, 0.3, 0.12])
    d = np.array([0.45, 0.6, 2.0, 0.8, 1.3])
    rate, minutes = 0.03, 0.8
    e = _mixture(d, mu, s, rate, minutes)
    for i in range(d.shape[0]):
        def base(b, i=i):
            return stats.lognorm.pdf(b, s[i], scale=math.exp(mu[i]))

        def joint(b, i=i):
            return base(b) * math.exp(-(d[i] - b) / minutes) / minutes

        def moment(fn, i=i):
            return integrate.quad(lambda b: joint(b) * fn(b), 1e-12, d[i], limit=200,
                                  epsabs=0.0, epsrel=1e-10)[0]

        f1 = moment(lambda b: 1.0)
        f0 = base(d[i])
        r = rate * f1 / ((1 - rate) * f0 + rate * f1)
        m1, m2 = moment(math.log) / f1, moment(lambda b: math.log(b) ** 2) / f1
        y = math.log(d[i])
        mean = (1 - r) * y + r * m1
        assert e.r[i] == pytest.approx(r, rel=1e-6, abs=1e-12)
        assert e.extra[i] == pytest.approx(moment(lambda b, i=i: d[i] - b) / f1, rel=1e-6)
        assert e.log_base[i] == pytest.approx(mean, rel=1e-6)
        assert e.log_base_var[i] == pytest.approx((1 - r) * y * y + r * m2 - mean ** 2,
                                                  rel=1e-5, abs=1e-12)
    assert e.loglik == pytest.approx(float(np.log((1 - rate) * stats.lognorm.pdf(
        d, s, scale=np.exp(mu)) + rate * np.array([
            integrate.quad(lambda b, i=i: stats.lognorm.pdf(b, s[i], scale=math.exp(mu[i]))
                           * math.exp(-(d[i] - b) / minutes) / minutes, 1e-12, d[i],
                           limit=200)[0] for i in range(d.shape[0])])).sum()), rel=1e-8)


def _stressed(rec, fatigue: float, seed: int, low: float = 0.0, high: float = 1.0):
    """``rec`` with a recorded stress, one ~ U[low, high] per folder (as at a folder's start),
    its durations x exp(fatigue x stress) (the env's ``fatigued_duration``, interruptions
    included)."""
    rng = np.random.default_rng(seed)
    per_folder = rng.uniform(low, high, (len(rec.operators), int(rec.folder.max()) + 1))
    lam = per_folder[rec.operator, rec.folder]
    return dataclasses.replace(rec, stress=lam, duration=rec.duration * np.exp(fatigue * lam),
                               columns=(*rec.columns, "stress"))


def test_round_trip_recovers_fatigue_from_recorded_stress(folder_assembly: Assembly) -> None:
    """A stress recorded per folder, durations x exp(0.2 stress): the folder effects' slope on
    it is fitted back (measured over 12 seeds at this size: 0.199 +- 0.016) with an interval
    around it, the rest as without; with interruptions as well, their delay is the one at no
    stress."""
    truth = _truth(folder_assembly)
    rec = _stressed(_draw(folder_assembly, truth, 24, 15, seed=7), 0.2, seed=7)
    fit = fit_population(rec, bootstrap=60, seed=0)
    assert fit.fatigue_note == "fitted"
    assert fit.fatigue == pytest.approx(0.2, abs=0.05)
    lo, hi = fit.intervals["fatigue"]
    assert lo <= 0.2 <= hi and hi - lo < 0.15
    mean_sd = float(np.mean([truth["task_log_sd"][t] for t in fit.task_ids]))
    assert float(np.mean(fit.task_log_sd)) == pytest.approx(mean_sd, abs=0.007)
    assert fit.sd_folder == pytest.approx(0.06, abs=0.012)
    plain = fit_population(dataclasses.replace(rec, stress=np.full(rec.num_rows, np.nan)),
                           bootstrap=0)
    assert plain.sd_folder > fit.sd_folder + 0.01  # the stress went into the days
    model = make_operator_model(folder_assembly, fit.to_cfg())
    assert model.fatigue == pytest.approx(fit.fatigue, rel=1e-5)
    both = fit_population(_stressed(_draw(folder_assembly, _interrupted(folder_assembly), 24, 15,
                                          seed=7), 0.2, seed=7), bootstrap=0)
    assert both.fatigue == pytest.approx(0.2, abs=0.05)
    assert both.interruption_rate == pytest.approx(0.03, abs=0.01)
    assert both.interruption_minutes == pytest.approx(1.0, abs=0.21)  # not x E[exp(0.2 stress)]


def test_fatigue_from_simulated_recordings_whose_stress_builds_up() -> None:
    """Recordings made by the simulator (``examples/simulate_stress_recordings.py``:
    ``stress_fatigue``, 48 operators x 15 folders under ``dispatch``), whose stress grows with
    each task: the fit finds the scenario's fatigue 0.2 (measured on seeds 5-7: 0.18-0.24), and
    about 0 where the scenario has none."""
    import runpy

    simulate = runpy.run_path(str(ROOT / "examples" / "simulate_stress_recordings.py"))["simulate"]
    fit = fit_population(simulate(seed=7), bootstrap=0)
    assert fit.fatigue_note == "fitted" and fit.fatigue == pytest.approx(0.2, abs=0.1)
    none = fit_population(simulate(seed=7, overrides=("scenario.operator_model.fatigue=0",)),
                          bootstrap=0)
    assert none.fatigue < 0.1


def test_fatigue_is_fitted_only_where_the_stress_can_identify_it(folder_assembly: Assembly
                                                                 ) -> None:
    rec = _draw(folder_assembly, {"kind": "population", "experience": [0, 0]}, 12, 10, seed=4)
    assert fit_population(rec, bootstrap=0).fatigue_note == "not fitted: no stress column"
    partial = _stressed(rec, 0.2, seed=1)
    partial.stress[::7] = np.nan
    fit = fit_population(partial, bootstrap=0)
    assert fit.fatigue == 0.0 and "not all" in fit.fatigue_note
    flat = _stressed(rec, 0.2, seed=1, low=0.5, high=0.5)  # the same stress everywhere
    fit = fit_population(flat, bootstrap=0)
    assert fit.fatigue == 0.0 and "does not vary" in fit.fatigue_note
    faster = fit_population(_stressed(rec, -0.3, seed=1), bootstrap=0)
    assert faster.fatigue_note == "fitted"
    assert faster.fatigue == 0.0  # the model's fatigue is >= 0: the constrained fit


def test_cli_fits_fatigue_from_a_stress_column(tmp_path: Path, capsys,
                                               folder_assembly: Assembly) -> None:
    rec = _stressed(_draw(folder_assembly, {"kind": "population", "experience": [0, 0]},
                          24, 10, seed=4), 0.3, seed=2)
    path = write_recordings(tmp_path / "stressed.csv", rec)
    out = tmp_path / "fit.yaml"
    assert main([str(path), f"out={out}", "bootstrap=20"]) == 0
    assert "fatigue " in capsys.readouterr().out
    block = yaml.safe_load(out.read_text())
    assert block["fatigue"] == pytest.approx(0.3, abs=0.08)
    assert "# fatigue: fitted" in out.read_text()
    assert make_operator_model(folder_assembly, block).fatigue == block["fatigue"]


def test_fit_is_fast_on_10k_rows(folder_assembly: Assembly) -> None:
    rec = _draw(folder_assembly, {"kind": "population", "experience": [0, 0]}, 40, 20, seed=1,
                missing=0.0)
    assert rec.num_rows == 10_400
    t0 = time.perf_counter()
    fit = fit_population(rec, bootstrap=200)
    seconds = time.perf_counter() - t0
    assert fit.bootstrap == 200
    assert seconds < 30, seconds  # ~1 s on one core; generous for a busy machine
    rec = _draw(folder_assembly, {"kind": "population", "experience": [0, 0],
                                  "interruption_rate": 0.03}, 40, 20, seed=1, missing=0.0)
    t0 = time.perf_counter()
    fit = fit_population(rec, bootstrap=200)
    seconds = time.perf_counter() - t0
    assert fit.interruption_test.verdict == "kept" and fit.bootstrap == 200
    assert seconds < 30, seconds  # ~1 s with interruptions


def test_too_little_data_is_refused(folder_assembly: Assembly) -> None:
    with pytest.raises(FitError, match="at least 2"):
        fit_population(_draw(folder_assembly, {"kind": "population"}, 1, 10, seed=0))
    with pytest.raises(FitError, match="more than one folder"):
        fit_population(_draw(folder_assembly, {"kind": "population"}, 5, 1, seed=0))


def test_cli_writes_yaml_and_figure(tmp_path: Path, capsys, folder_assembly: Assembly) -> None:
    out = tmp_path / "fitted.yaml"
    rc = main([str(EXAMPLE), "assembly=folder", f"out={out}", "bootstrap=50"])
    assert rc == 0
    report = capsys.readouterr().out
    assert "sd_operator" in report and "learning_slope" in report and "95 % interval" in report
    assert "interruptions: none detected" in report
    assert f"wrote {out}" in report
    block = yaml.safe_load(out.read_text())
    assert block["kind"] == "population" and set(block["task_means"]) == {
        folder_assembly.tasks[i].id for i in folder_assembly.operator_tasks}
    make_operator_model(folder_assembly, block)
    png = tmp_path / "fitted_qq.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fitted.yaml", "fitted_qq.png"]


def test_cli_interruptions_off(tmp_path: Path, capsys) -> None:
    out = tmp_path / "fitted.yaml"
    assert main([str(EXAMPLE), f"out={out}", "bootstrap=0", "interruptions=off"]) == 0
    assert "interruptions: not fitted (interruptions=off)" in capsys.readouterr().out
    assert "# interruptions: not fitted" in out.read_text()
    assert yaml.safe_load(out.read_text())["interruption_rate"] == 0.0


def test_cli_help_and_unwritable_output(tmp_path: Path, capsys) -> None:
    assert main(["--help"]) == 0
    assert capsys.readouterr().out.startswith("usage: python -m hrc_torchrl.fit")
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main([str(EXAMPLE), f"out={blocker}/fit.yaml", f"figure={tmp_path}/qq.png",
                 "bootstrap=0"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("error: cannot write"), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]  # the figure was taken back


def _bad_csv(tmp_path: Path, text: str) -> str:
    p = tmp_path / "in" / "bad.csv"
    p.parent.mkdir(exist_ok=True)
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("make_args,what", [
    (lambda d: [], "usage"),
    (lambda d: [str(d / "missing.csv")], "file not found"),
    (lambda d: [str(EXAMPLE), "assembly=nope"], "unknown assembly 'nope'"),
    (lambda d: [str(EXAMPLE), "asembly=folder"], "asembly: unknown option"),
    (lambda d: [str(EXAMPLE), "out=fit.txt"], "out: expected a .yaml file"),
    (lambda d: [str(EXAMPLE), "figure=fit.pdf"], "figure: expected a .png file"),
    (lambda d: [str(EXAMPLE), "floor=abc"], "floor: expected a number, got 'abc'"),
    (lambda d: [str(EXAMPLE), "floor=0"], "floor: expected a positive number"),
    (lambda d: [str(EXAMPLE), "bootstrap=-1"], "bootstrap: expected an integer in [0, 100000]"),
    (lambda d: [str(EXAMPLE), str(EXAMPLE)], "a second recordings file"),
    (lambda d: [str(EXAMPLE), "interruptions=yes"],
     "interruptions: expected one of ['auto', 'off'], got 'yes'"),
    (lambda d: [_bad_csv(d, "operator,folder,task,duration_min\nA,0,1,30\nA,0,2,41\n")],
     "looks like seconds"),
    (lambda d: [_bad_csv(d, "operator,folder,task,duration_min\nA,0,1,0.5\nA,1,1,0.5\n")],
     "at least 2"),
    (lambda d: [_bad_csv(d, "operator,folder,task,duration_min\nA,0,1,0.5\nA,0,99,0.5\n")],
     "line 3, column task: unknown task id 99"),
])
def test_cli_bad_input_exit_2_one_line_nothing_written(tmp_path: Path, capsys, monkeypatch,
                                                       make_args, what: str) -> None:
    monkeypatch.chdir(tmp_path)
    args = make_args(tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(args) == 2
    cap = capsys.readouterr()
    assert cap.out == ""
    lines = cap.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and what in lines[0], cap.err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before


def test_written_example_matches_the_shipped_fitted_block(tmp_path: Path) -> None:
    """conf/population/fitted_synthetic.yaml is the output of the documented command."""
    out = tmp_path / "fitted_synthetic.yaml"
    assert main([str(EXAMPLE), f"out={out}"]) == 0
    shipped = ROOT / "conf" / "population" / "fitted_synthetic.yaml"
    assert yaml.safe_load(out.read_text()) == yaml.safe_load(shipped.read_text())


def test_writer_and_fit_agree_on_a_file(tmp_path: Path, folder_assembly: Assembly) -> None:
    from hrc_torchrl.problem.recordings import load_recordings

    rec = _draw(folder_assembly, {"kind": "population", "experience": [0, 0]}, 6, 8, seed=5)
    path = write_recordings(tmp_path / "r.csv", rec)
    a = fit_population(rec, bootstrap=0)
    b = fit_population(load_recordings(path, folder_assembly), bootstrap=0)
    assert b.sd_folder == pytest.approx(a.sd_folder, abs=1e-5)  # 6-decimal durations
    np.testing.assert_allclose(b.task_means, a.task_means, rtol=1e-5)


def test_operator_paces_and_slopes_in_the_report(folder_assembly: Assembly, capsys) -> None:
    """Operator B takes exactly 1.2 x operator A's time on every entry, C 0.9 x: the fitted paces
    keep those ratios exactly, and the straight-line slopes are each operator's own."""
    base = make_operator_model(folder_assembly, {"kind": "population", "experience": [0, 0]}
                               ).sample((1, 12), torch.Generator().manual_seed(9)).double()
    times = torch.cat([base, 1.2 * base, 0.9 * base])
    fit = fit_population(recordings_from_times(folder_assembly, times, operators=["A", "B", "C"]),
                         bootstrap=0)
    assert fit.operator_ids == ("A", "B", "C")
    pace = fit.operator_pace
    assert pace[1] / pace[0] == pytest.approx(1.2, rel=1e-9)
    assert pace[2] / pace[0] == pytest.approx(0.9, rel=1e-9)
    assert float(np.exp(np.log(pace).mean())) == pytest.approx(1.0, rel=1e-9)
    assert fit.operator_slope == pytest.approx(np.full(3, fit.operator_slope[0]), rel=1e-9)
    assert fit.operator_folders.tolist() == [12, 12, 12]
    from hrc_torchrl.fit import format_report

    report = format_report(fit, "x.csv")
    assert "pace" in report and "\n               B      12  1.1" in report
