"""The reproduction driver runs end to end on a tiny budget and writes a report with verdicts."""

from __future__ import annotations

from hrc_torchrl.reproduce import main

TINY = ["train.episodes=16", "env.num_envs=8", "collector.frames_per_batch=64",
        "collector.init_random_frames=64", "buffer.batch_size=32", "train.eval_every_frames=256",
        "train.eval_episodes=8", "train.final_eval_episodes=8", "checkpointing.every_frames=512"]


def test_reproduce_tiny(tmp_path):
    args = ["--seeds", "0", "--scenarios", "high_variance", "stress", "--eval-episodes", "12",
            "--work", str(tmp_path / "work"), "--out", str(tmp_path / "docs")]
    for o in TINY:
        args += ["--train-override", o]
    assert main(args) == 0
    report = (tmp_path / "docs" / "results.md").read_text()
    assert "python -m hrc_torchrl.reproduce" in report
    for needle in ("## high_variance", "## stress", "(2) high_variance", "(4) Stress",
                   "## Ablations", "obs_extended", "reward_task_duration"):
        assert needle in report, needle
    assert "Beats static: **" in report and "Less stress: **" in report
    figs = list((tmp_path / "docs" / "figures").glob("*.png"))
    assert any("boxplot" in f.name for f in figs)
    assert any(f.name.startswith("stress_iteration_stress") for f in figs)
    for f in figs:
        assert f"figures/{f.name}" in report
