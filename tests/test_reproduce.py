"""The reproduction report: each verdict's values on synthetic evaluation results where the claim
holds and where it fails, the markdown they render to, and the driver end to end on a tiny budget.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from hrc_torchrl import reproduce

pytestmark = pytest.mark.slow  # long end-to-end runs (pyproject.toml's markers)

TINY = ["train.episodes=16", "env.num_envs=8", "collector.frames_per_batch=64",
        "collector.init_random_frames=64", "buffer.batch_size=32", "train.eval_every_frames=1024",
        "train.eval_episodes=8", "train.final_eval_episodes=8", "checkpointing.every_frames=512"]


# ----------------------------------------------------------------------------- synthetic results
def _sched(mean: float, p95: float | None = None, outliers: int = 0,
           vs_static: tuple[float, float, float] | None = None, **extra) -> dict:
    """One scheduler's entry of results.json ``stats`` (total times in minutes)."""
    s = {"total_time": {"mean": mean, "p95": mean + 0.5 if p95 is None else p95,
                        "outliers": outliers}, **extra}
    if vs_static is not None:
        s["vs_static"] = dict(zip(("mean", "ci_low", "ci_high"), vs_static, strict=True))
    return s


def _stress_sched(mean: float, share: float, folder_medians: list[float], ret: float) -> dict:
    return _sched(mean, steps_above_threshold={"share": share},
                  iteration_time={"median": folder_medians}, **{"return": {"mean": ret}})


def _result(stats: dict, run_dir: Path | None = None,
            times: dict[str, list[float]] | None = None) -> dict:
    """An evaluation result as the report reads it; with ``times`` (scheduler → per-folder total
    time) an episodes.csv is written to ``run_dir`` for the paired differences."""
    res = {"stats": stats, "table": "| scheduler | mean |", "figures": []}
    if times is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        with open(run_dir / "episodes.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "scheduler", "total_time"])
            for name, ts in times.items():
                w.writerows([e, name, f"{t:.6f}"] for e, t in enumerate(ts))
        res["_dir"] = str(run_dir)
    return res


def _no_paired(result, name, base):
    raise AssertionError("these verdicts read only results.json stats")


def golden_evals(tmp: Path) -> tuple[dict, dict, dict]:
    """Two seeds on every scenario with every verdict's yes and no; constant per-folder
    differences make the paired CIs exact (mean = both bounds)."""
    folders = [6.0, 6.2, 6.4, 6.1]

    def shifted(d: float) -> list[float]:
        return [t + d for t in folders]

    evals = {
        "low_variance": [_result({"static": _sched(6.0), "rl": _sched(5.99, vs_static=(
            -0.01, -0.02, -0.004))}), _result({"static": _sched(6.2), "rl": _sched(
                6.1, vs_static=(-0.1, -0.12, -0.08))})],
        "high_variance": [
            _result({"static": _sched(6.3, outliers=15), "dispatch": _sched(6.1),
                     "rl": _sched(6.2, outliers=2, vs_static=(-0.153, -0.17, -0.136))},
                    tmp / "hv0", {"rl": shifted(0.03), "dispatch": folders}),
            _result({"static": _sched(6.3, outliers=15), "dispatch": _sched(6.1),
                     "rl": _sched(6.2, outliers=22, vs_static=(-0.156, -0.169, -0.142))},
                    tmp / "hv1", {"rl": shifted(0.01), "dispatch": folders})],
        "bimodal": [
            _result({"static": _sched(6.2, outliers=122), "dispatch": _sched(6.09),
                     "rl": _sched(6.1, outliers=11, vs_static=(-0.1, -0.12, 0.004))},
                    tmp / "bi0", {"rl": shifted(-0.02), "dispatch": folders}),
            _result({"static": _sched(6.2, outliers=122), "dispatch": _sched(6.09),
                     "rl": _sched(6.1, outliers=2, vs_static=(-0.11, -0.13, -0.09))},
                    tmp / "bi1", {"rl": shifted(0.02), "dispatch": folders})],
        "stress": [_result({"static": _sched(91.5), "static_rest": _stress_sched(
            108.6, 0.493, [6.0, 6.1, 6.05], -819.78), "rl": _stress_sched(
                116.3, 0.0, [6.1, 6.2, 6.107], -116.3)}) for _ in range(2)],
    }
    base_times = {"static": shifted(1.0), "static_saa": shifted(0.5), "dispatch": folders,
                  "dispatch_greedy": shifted(0.2)}
    p95 = {"static": 7.2, "static_saa": 7.1, "dispatch": 6.7, "dispatch_greedy": 6.69}

    def tuned_result(name: str, rl_shift: float, rl_p95: float) -> dict:
        stats = {b: _sched(6.2, p95=p) for b, p in p95.items()}
        stats["rl"] = _sched(6.1, p95=rl_p95, vs_clairvoyant={"mean": 0.168, "pct": 2.83})
        return _result(stats, tmp / name, {**base_times, "rl": shifted(rl_shift)})

    tuned = {"high_variance": [tuned_result("t0", -0.004, 6.67), tuned_result("t1", -0.1, 6.69)]}
    ens = {"high_variance": tuned_result("ens", -0.3, 6.6)}
    return evals, tuned, ens


# ----------------------------------------------------------------------------- verdict values
@pytest.mark.parametrize(("rl_deltas", "holds"), [
    ([-0.03, 0.05], True),    # -0.5% and +0.83% of static's 6.0
    ([-0.03, -0.07], False),  # the second seed is 1.17% faster: not "≈"
    ([0.061, 0.0], False),    # 1.02% slower on one seed
])
def test_claim_1_rl_similar_to_static_within_one_percent_on_every_seed(rl_deltas, holds):
    rows = [_result({"static": _sched(6.0), "rl": _sched(6.0 + d, vs_static=(d, d - .01, d + .01))})
            for d in rl_deltas]
    (v,) = reproduce.paper_verdicts({"low_variance": rows}, paired=_no_paired)
    assert (v.claim, v.scenario, v.baseline) == ("1", "low_variance", "static")
    assert v.numbers["static_mean"] == pytest.approx(6.0)
    assert v.numbers["pct"] == pytest.approx(tuple(100 * d / 6.0 for d in rl_deltas))
    assert v.numbers["delta"][0] == reproduce.Interval(rl_deltas[0], rl_deltas[0] - .01,
                                                       rl_deltas[0] + .01)
    assert v.components == {"similar": holds} and v.holds is holds
    md = reproduce.verdict_md(v)
    assert md.startswith("**(1) Low variance: RL ≈ static.** Criterion: the mean paired "
                         "difference RL − static is within ±1% of static's mean, for every seed.")
    assert md.endswith("**Holds.**" if holds else "**Does not hold.**")


@pytest.mark.parametrize(("ci_high", "outliers_rl", "beats", "fewer"), [
    ((-0.01, -0.02), (2, 3), True, True),   # CI below 0 on both seeds, fewer outliers on both
    ((-0.01, 0.02), (2, 3), False, True),   # the second seed's CI straddles 0
    ((-0.01, -0.02), (2, 15), True, False),  # as many outliers as static on the second seed
    ((0.0, -0.02), (20, 3), False, False),   # a CI touching 0 is not below it; more outliers
])
@pytest.mark.parametrize(("claim", "scenario"), [("2", "high_variance"), ("3", "bimodal")])
def test_claims_2_3_rl_beats_static_with_fewer_outliers(claim, scenario, ci_high, outliers_rl,
                                                        beats, fewer):
    rows = [_result({"static": _sched(6.3, outliers=15),
                     "rl": _sched(6.2, outliers=o, vs_static=(hi - 0.05, hi - 0.1, hi))})
            for hi, o in zip(ci_high, outliers_rl, strict=True)]
    (v,) = reproduce.paper_verdicts({scenario: rows}, paired=_no_paired)
    assert (v.claim, v.scenario) == (claim, scenario)
    assert v.components == {"beats": beats, "fewer_outliers": fewer}
    assert v.holds is (beats and fewer)
    assert v.numbers["outliers_rl"] == outliers_rl and v.numbers["outliers_static"] == (15, 15)
    assert [d.ci_high for d in v.numbers["delta"]] == pytest.approx(ci_high)
    md = reproduce.verdict_md(v)
    assert md.startswith(f"**({claim}) {scenario}: RL beats static, with far fewer outliers.**")
    assert f"outliers RL {list(outliers_rl)} vs static [15, 15]." in md
    assert md.endswith(f"Beats static: **{'yes' if beats else 'no'}**; fewer outliers: "
                       f"**{'yes' if fewer else 'no'}**.")


@pytest.mark.parametrize(("share_rl", "folder_rl", "less", "longer"), [
    ((0.0, 0.1), (6.2, 6.3), True, True),
    ((0.0, 0.5), (6.2, 6.3), False, True),   # the second seed is as stressed as static_rest
    ((0.0, 0.1), (6.2, 6.0), True, False),   # the second seed's folders are shorter
    ((0.6, 0.1), (6.05, 6.3), False, False),  # more stress; equal median time is not longer
])
def test_claim_4_rl_less_stress_at_the_cost_of_longer_folders(share_rl, folder_rl, less, longer):
    rows = [_result({"static_rest": _stress_sched(108.6, 0.5, [6.0, 6.05, 6.1], -819.8),
                     "rl": _stress_sched(116.3, s, [f - 0.1, f, f + 0.1], -116.3)})
            for s, f in zip(share_rl, folder_rl, strict=True)]
    (v,) = reproduce.paper_verdicts({"stress": rows}, paired=_no_paired)
    assert (v.claim, v.baseline) == ("4", "static_rest")
    assert v.components == {"less_stress": less, "longer_folders": longer}
    assert v.holds is (less and longer)
    assert v.numbers["folder_time_rl"] == pytest.approx(folder_rl)  # median over iterations
    assert v.numbers["folder_time_static_rest"] == pytest.approx((6.05, 6.05))
    assert v.numbers["share_rl"] == share_rl and v.numbers["return_rl"] == (-116.3, -116.3)
    md = reproduce.verdict_md(v)
    assert md.endswith(f"Less stress: **{'yes' if less else 'no'}**; longer folders: "
                       f"**{'yes' if longer else 'no'}**.")


@pytest.mark.parametrize(("rl_minus_dispatch", "outcome"), [
    ((-0.02, -0.01), "RL is better"),
    ((0.02, 0.01), "dispatch is better"),
    ((-0.02, 0.01), "no clear winner"),  # seeds disagree
    ((0.0, 0.0), "no clear winner"),     # a CI at 0 is neither below nor above it
    # faster / slower on average on both seeds, but each CI straddles 0
    (([-0.2, 0.1] * 2, [-0.2, 0.1] * 2), "no clear winner"),
    (([0.2, -0.1] * 2, [0.2, -0.1] * 2), "no clear winner"),
])
def test_rl_vs_dispatch_reads_the_paired_differences_of_episodes_csv(tmp_path, rl_minus_dispatch,
                                                                      outcome):
    """Each seed's RL − dispatch per folder: one number (every folder) or one per folder."""
    folders = [6.0, 6.2, 6.4, 6.1]
    diffs = [[d] * 4 if isinstance(d, float) else d for d in rl_minus_dispatch]
    rows = [_result({"static": _sched(6.3), "dispatch": _sched(6.1),
                     "rl": _sched(6.1, vs_static=(-0.2, -0.3, -0.1))}, tmp_path / f"s{k}",
                    {"rl": [t + x for t, x in zip(folders, d, strict=True)], "dispatch": folders})
            for k, d in enumerate(diffs)]
    verdicts = reproduce.paper_verdicts({"high_variance": rows})
    assert [v.claim for v in verdicts] == ["2", "dispatch"]
    v = verdicts[1]
    for delta, d in zip(v.numbers["delta"], diffs, strict=True):
        assert delta.mean == pytest.approx(sum(d) / 4, abs=1e-9)
        if len(set(d)) == 1:  # a constant difference: the bootstrap CI collapses onto it
            assert (delta.ci_low, delta.ci_high) == pytest.approx((d[0], d[0]), abs=1e-9)
        else:
            assert delta.ci_low < 0 < delta.ci_high
    assert v.components == {"rl_better": outcome == "RL is better",
                            "dispatch_better": outcome == "dispatch is better"}
    assert v.holds is (outcome == "RL is better")
    assert reproduce.verdict_md(v).endswith(f". **{outcome}** (95% CI on every seed).")


def test_no_dispatch_verdict_without_dispatch_in_the_evaluation():
    rows = [_result({"static": _sched(6.3), "rl": _sched(6.1, vs_static=(-.2, -.3, -.1))})]
    assert [v.claim for v in reproduce.paper_verdicts({"bimodal": rows}, _no_paired)] == ["3"]


@pytest.mark.parametrize(("ci", "p95_rl", "mean_ok", "p95_ok"), [
    (((-0.02, -0.03, -0.01), (-0.01, -0.02, -0.001)), (6.6, 6.65), True, True),
    # faster on average on both seeds, but the second seed's CI straddles 0
    (((-0.02, -0.03, -0.01), (-0.01, -0.02, 0.005)), (6.6, 6.65), False, True),
    (((-0.02, -0.03, -0.01), (-0.01, -0.02, -0.001)), (6.6, 6.75), True, False),
])
def test_target_verdict_is_a_pure_function_of_stats_and_paired_differences(ci, p95_rl, mean_ok,
                                                                           p95_ok):
    rows = [_result({"dispatch": _sched(6.1, p95=6.7), "rl": _sched(6.1, p95=p)})
            for p in p95_rl]
    deltas = [reproduce.Interval(*c) for c in ci]
    v = reproduce.target_verdict("bimodal", rows, "dispatch", deltas)
    assert (v.claim, v.scenario, v.baseline) == ("target", "bimodal", "dispatch")
    assert v.numbers == {"delta": tuple(deltas), "p95_rl": p95_rl, "p95_baseline": (6.7, 6.7)}
    assert v.components == {"beats_mean": mean_ok, "beats_p95": p95_ok}
    assert v.holds is (mean_ok and p95_ok)
    assert reproduce.target_md(v, "  - ", per="") == (
        "  - vs dispatch: paired RL − dispatch " + "; ".join(d.md() for d in deltas)
        + f"; p95 RL/dispatch 6.600/6.700, {p95_rl[1]:.3f}/6.700. Beats on mean: "
        f"**{'yes' if mean_ok else 'no'}**; on p95: **{'yes' if p95_ok else 'no'}**.")


def test_tuned_target_per_baseline_on_mean_and_p95(tmp_path):
    _, tuned, ens = golden_evals(tmp_path)
    rows = tuned["high_variance"]
    verdicts = reproduce.target_verdicts("high_variance", rows)
    assert [v.baseline for v in verdicts] == list(reproduce.TUNED_BASELINES)
    # RL − base per folder: seed 0 is 0.004 min faster than dispatch, seed 1 0.1 min
    by_base = {v.baseline: v for v in verdicts}
    assert [d.mean for d in by_base["dispatch"].numbers["delta"]] == pytest.approx([-.004, -.1])
    assert by_base["static"].numbers["p95_baseline"] == (7.2, 7.2)
    assert by_base["static"].numbers["p95_rl"] == (6.67, 6.69)
    expect = {"static": (True, True), "static_saa": (True, True), "dispatch": (True, True),
              # p95 6.69 on seed 1 is not below dispatch_greedy's 6.69
              "dispatch_greedy": (True, False)}
    for base, (mean_ok, p95_ok) in expect.items():
        v = by_base[base]
        assert v.components == {"beats_mean": mean_ok, "beats_p95": p95_ok}, base
        assert v.holds is (mean_ok and p95_ok)
        assert reproduce.target_md(v).endswith(
            f"Beats on mean: **{'yes' if mean_ok else 'no'}**; on p95: "
            f"**{'yes' if p95_ok else 'no'}**.")
    text = "\n".join(reproduce.tuned_text(tuned, ens, [0, 1]))
    assert ("- vs dispatch_greedy: paired RL − dispatch_greedy per seed -0.204 [-0.204, -0.204]; "
            "-0.300 [-0.300, -0.300]; p95 RL/dispatch_greedy 6.670/6.690, 6.690/6.690. Beats on "
            "mean: **yes**; on p95: **no**.") in text
    assert ("  - vs dispatch_greedy: paired RL − dispatch_greedy -0.500 [-0.500, -0.500]; p95 "
            "RL/dispatch_greedy 6.600/6.690. Beats on mean: **yes**; on p95: **yes**.") in text


def test_verdicts_are_data_and_the_claims_markdown_is_rendered_from_them(tmp_path):
    evals, _, _ = golden_evals(tmp_path)
    verdicts = reproduce.paper_verdicts(evals)
    assert [(v.claim, v.scenario, v.holds) for v in verdicts] == [
        ("1", "low_variance", False), ("2", "high_variance", False), ("3", "bimodal", False),
        ("dispatch", "high_variance", False), ("dispatch", "bimodal", False),
        ("4", "stress", True)]
    with pytest.raises(AttributeError):
        verdicts[0].holds = True  # frozen
    assert reproduce.claims_text(evals) == [
        "## The paper's claims, answered with these numbers", "",
        *[line for v in verdicts for line in (reproduce.verdict_md(v), "")]]
    tuned = golden_evals(tmp_path)[1]["high_variance"]
    with pytest.raises(ValueError, match="claim 'target' is not a paper claim"):
        reproduce.verdict_md(reproduce.target_verdicts("high_variance", tuned)[0])


# the report for golden_evals() as the f-string renderer that preceded the Verdict objects wrote it
GOLDEN_CLAIMS = "\n".join([
    "## The paper's claims, answered with these numbers",
    "",
    ("**(1) Low variance: RL ≈ static.** Criterion: the mean paired difference RL − static "
     "is within ±1% of static's mean, for every seed. Per seed: -0.010 min [-0.020, -0.004] "
     "(-0.16%); -0.100 min [-0.120, -0.080] (-1.64%). **Does not hold.**"),
    "",
    ("**(2) high_variance: RL beats static, with far fewer outliers.** Criterion: the 95% "
     "bootstrap CI of the paired difference lies below 0 for every seed, and RL has fewer "
     "box-plot outliers (1.5·IQR) than static. Per seed Δ: -0.153 [-0.170, -0.136]; -0.156 "
     "[-0.169, -0.142]; outliers RL [2, 22] vs static [15, 15]. Beats static: **yes**; fewer "
     "outliers: **no**."),
    "",
    ("**(3) bimodal: RL beats static, with far fewer outliers.** Criterion: the 95% "
     "bootstrap CI of the paired difference lies below 0 for every seed, and RL has fewer "
     "box-plot outliers (1.5·IQR) than static. Per seed Δ: -0.100 [-0.120, +0.004]; -0.110 "
     "[-0.130, -0.090]; outliers RL [11, 2] vs static [122, 122]. Beats static: **no**; "
     "fewer outliers: **yes**."),
    "",
    ("**(beyond the paper) high_variance: RL vs the online `dispatch` rule.** Paired RL − "
     "dispatch per seed: +0.030 [+0.030, +0.030]; +0.010 [+0.010, +0.010]. **dispatch is "
     "better** (95% CI on every seed)."),
    "",
    ("**(beyond the paper) bimodal: RL vs the online `dispatch` rule.** Paired RL − dispatch "
     "per seed: -0.020 [-0.020, -0.020]; +0.020 [+0.020, +0.020]. **no clear winner** (95% "
     "CI on every seed)."),
    "",
    ("**(4) Stress: RL keeps stress below Λ* at the cost of a longer time per folder than "
     "static_rest.** Criterion: RL's share of decision steps with Λ ≥ Λ* is below "
     "static_rest's, and RL's median per-folder time is above static_rest's. Per seed: share "
     "above Λ* RL 0.0%, 0.0% vs static_rest 49.3%, 49.3%; median folder time RL 6.107, 6.107 "
     "vs static_rest 6.050, 6.050 min; return (eq. 3) RL -116.3, -116.3 vs static_rest "
     "-819.8, -819.8. Less stress: **yes**; longer folders: **yes**."),
    "",
])
GOLDEN_TUNED = "\n".join([
    "## Tuned RL (beyond the paper): the quality target",
    "",
    ("`+experiment=tuned` (`conf/experiment/tuned.yaml`): the same Double DQN and network, "
     "with the extended observation, potential-based reward shaping "
     "(`reward.shaping=makespan`: Φ = −certainty-equivalent minutes left; every policy's "
     "return moves by the same constant, so the optimum is unchanged), 48000 training "
     "episodes with the learning rate decayed linearly to 1e-4, and best.pt chosen on 1000 "
     "validation folders. The search that led to it: `docs/tuning.md`. Target: RL beats each "
     "baseline on mean total time with a paired 95% CI below 0, and on p95, for every seed. "
     "Two dispatching rules: `dispatch` (ours: re-solves the expected-time split of the "
     "remaining common tasks at every decision) and `dispatch_greedy` (the textbook rule: "
     "exclusive tasks first, longest first, common tasks to whichever agent frees first). "
     "How much any online scheduler can gain over `dispatch` is measured apart, by a "
     "look-ahead over it (`rollout`, too slow for this report): `docs/tuning.md`."),
    "",
    "### high_variance",
    "",
    "| scheduler | mean |",
    "",
    ("Tuned RL across seeds — mean 6.100 (seeds: 6.100, 6.100); p95 6.680 (seeds: 6.670, "
     "6.690)."),
    "",
    ("- vs static: paired RL − static per seed -1.004 [-1.004, -1.004]; -1.100 [-1.100, "
     "-1.100]; p95 RL/static 6.670/7.200, 6.690/7.200. Beats on mean: **yes**; on p95: "
     "**yes**."),
    ("- vs static_saa: paired RL − static_saa per seed -0.504 [-0.504, -0.504]; -0.600 "
     "[-0.600, -0.600]; p95 RL/static_saa 6.670/7.100, 6.690/7.100. Beats on mean: **yes**; "
     "on p95: **yes**."),
    ("- vs dispatch: paired RL − dispatch per seed -0.004 [-0.004, -0.004]; -0.100 [-0.100, "
     "-0.100]; p95 RL/dispatch 6.670/6.700, 6.690/6.700. Beats on mean: **yes**; on p95: "
     "**yes**."),
    ("- vs dispatch_greedy: paired RL − dispatch_greedy per seed -0.204 [-0.204, -0.204]; "
     "-0.300 [-0.300, -0.300]; p95 RL/dispatch_greedy 6.670/6.690, 6.690/6.690. Beats on "
     "mean: **yes**; on p95: **no**."),
    "- gap to clairvoyant (per seed): 0.168 (2.83%), 0.168 (2.83%)",
    ("- seed ensemble (not one of the per-seed policies above: `rl` greedy on the mean "
     "Q-values of seeds 0, 1, evaluate `checkpoint=[run_a,run_b,...]`): mean 6.100, p95 "
     "6.600"),
    ("  - vs static: paired RL − static -1.300 [-1.300, -1.300]; p95 RL/static 6.600/7.200. "
     "Beats on mean: **yes**; on p95: **yes**."),
    ("  - vs static_saa: paired RL − static_saa -0.800 [-0.800, -0.800]; p95 RL/static_saa "
     "6.600/7.100. Beats on mean: **yes**; on p95: **yes**."),
    ("  - vs dispatch: paired RL − dispatch -0.300 [-0.300, -0.300]; p95 RL/dispatch "
     "6.600/6.700. Beats on mean: **yes**; on p95: **yes**."),
    ("  - vs dispatch_greedy: paired RL − dispatch_greedy -0.500 [-0.500, -0.500]; p95 "
     "RL/dispatch_greedy 6.600/6.690. Beats on mean: **yes**; on p95: **yes**."),
    "",
])


def test_report_text_is_unchanged_from_the_f_string_renderer(tmp_path):
    evals, tuned, ens = golden_evals(tmp_path)
    assert "\n".join(reproduce.claims_text(evals)) == GOLDEN_CLAIMS
    assert "\n".join(reproduce.tuned_text(tuned, ens, [0, 1])) == GOLDEN_TUNED


def test_report_names_paths_inside_the_repository_relative_to_its_root(tmp_path, monkeypatch):
    root = reproduce.REPO_ROOT
    assert (root / "hrc_torchrl" / "reproduce.py").is_file()
    assert reproduce.report_path(root / "outputs" / "reproduce") == "outputs/reproduce"
    monkeypatch.chdir(tmp_path)
    assert reproduce.report_path(root / "outputs" / "reproduce") == "outputs/reproduce"
    assert reproduce.report_path(Path("outputs/reproduce")) == "outputs/reproduce"  # cwd-relative
    assert reproduce.report_path(tmp_path / "work") == "work"


def test_committed_results_md_holds_no_absolute_path():
    text = (reproduce.REPO_ROOT / "docs" / "results.md").read_text()
    assert "- raw outputs: `outputs/reproduce` (" in text
    for needle in ("`/", " /work", " /home", " /tmp", " /Users"):
        assert needle not in text, needle


# ----------------------------------------------------------------------------- end to end
def _evaluations(work: Path, names: list[str]) -> dict[str, list[dict]]:
    """The evaluations the report was written from, read back from their results.json."""
    out = {}
    for name in names:
        d = work / "eval" / f"{name}-s0"
        res = json.loads((d / "results.json").read_text())
        res["_dir"] = str(d)
        out[name] = [res]
    return out


def test_reproduce_tiny(tmp_path):
    args = ["--seeds", "0", "--scenarios", "high_variance", "stress", "--eval-episodes", "12",
            "--ablations", "reward_shaping", "--work", str(tmp_path / "work"),
            "--out", str(tmp_path / "docs")]
    for o in TINY:
        args += ["--train-override", o]
    assert reproduce.main(args) == 0
    report = (tmp_path / "docs" / "results.md").read_text()
    assert "python -m hrc_torchrl.reproduce" in report
    for needle in ("## high_variance", "## stress", "(2) high_variance", "(4) Stress",
                   "## Ablations", "| reward_shaping |", "## Tuned RL", "### high_variance",
                   "vs dispatch: paired RL − dispatch",
                   "vs dispatch_greedy: paired RL − dispatch_greedy"):
        assert needle in report, needle
    # only the ablation asked for (--ablations) was trained and reported
    assert "obs_extended" not in report and "reward_task_duration" not in report
    assert sorted(p.name for p in (tmp_path / "work").glob("ablation_*")) == [
        "ablation_reward_shaping"]
    # every verdict shows what the evaluation's results.json says, yes or no
    verdicts = reproduce.paper_verdicts(_evaluations(tmp_path / "work",
                                                     ["high_variance", "stress"]))
    assert [v.claim for v in verdicts] == ["2", "dispatch", "4"]
    for v in verdicts:
        assert f"\n{reproduce.verdict_md(v)}\n" in report, v.claim
    tuned = json.loads((tmp_path / "work" / "eval" / "tuned-high_variance-s0" / "results.json")
                       .read_text())
    tuned["_dir"] = str(tmp_path / "work" / "eval" / "tuned-high_variance-s0")
    for v in reproduce.target_verdicts("high_variance", [tuned]):
        assert f"\n{reproduce.target_md(v)}\n" in report, v.baseline
    raw = next(line for line in report.splitlines() if line.startswith("- raw outputs: "))
    assert raw.startswith(f"- raw outputs: `{reproduce.report_path(tmp_path / 'work')}` (")
    assert "`/" not in raw  # relative to the current directory: tmp_path is outside the repo
    assert "### stress" not in report  # the tuned recipe is for setup 1 only
    figs = list((tmp_path / "docs" / "figures").glob("*.png"))
    assert any("boxplot" in f.name for f in figs)
    assert any(f.name.startswith("stress_iteration_stress") for f in figs)
    for f in figs:
        assert f"figures/{f.name}" in report
    # the report can be regenerated from the same runs without training again
    assert reproduce.main(args + ["--skip-train"]) == 0
    again = (tmp_path / "docs" / "results.md").read_text()
    assert "report regenerated by" in again and "(beyond the paper) high_variance" in again


def test_reproduce_tiny_two_seeds_reports_the_seed_ensemble(tmp_path):
    args = ["--seeds", "0", "1", "--scenarios", "high_variance", "--no-ablations",
            "--eval-episodes", "12", "--work", str(tmp_path / "work"),
            "--out", str(tmp_path / "docs")]
    for o in TINY:
        args += ["--train-override", o]
    assert reproduce.main(args) == 0
    report = (tmp_path / "docs" / "results.md").read_text()
    assert "seed ensemble" in report and "mean Q-values of seeds 0, 1" in report
    section = report[report.index("- seed ensemble"):]
    for base in ("static", "static_saa", "dispatch", "dispatch_greedy"):
        assert f"  - vs {base}: " in section, base
    res = json.loads((tmp_path / "work" / "eval" / "tuned-high_variance-ensemble"
                      / "results.json").read_text())
    members = [str(tmp_path / "work" / "tuned" / f"high_variance-s{k}" / "checkpoints"
                   / "best.pt") for k in (0, 1)]
    assert res["meta"]["checkpoint"] == members
    assert res["meta"]["schedulers"] == ["static", "static_saa", "dispatch", "dispatch_greedy",
                                         "rl"]


@pytest.mark.parametrize(("argv", "fragment"), [
    (["--ablations", "obs_paper"], "--ablations: invalid choice: 'obs_paper'"),
    (["--scenarios", "nope"], "--scenarios: unknown ['nope']"),
])
def test_bad_selection_is_refused_before_anything_runs(tmp_path, capsys, argv, fragment):
    with pytest.raises(SystemExit) as info:
        reproduce.main([*argv, "--work", str(tmp_path / "work"), "--out", str(tmp_path / "d")])
    assert info.value.code == 2 and fragment in capsys.readouterr().err
    assert not (tmp_path / "work").exists() and not (tmp_path / "d").exists()
