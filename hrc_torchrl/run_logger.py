"""Run logging: a metrics CSV that is always written, plus Weights & Biases (offline by default).

The CSV (``metrics.csv`` in the run directory) has a fixed header (:data:`METRIC_COLUMNS`, plus
:data:`AVERAGE_COLUMNS` when the run averages weights); each row is flushed as it is written. It
holds no wall-clock values, so the same seed on CPU gives the same file (speeds go to ``timings.csv`` and to W&B). On resume, :meth:`RunLogger.truncate_after` drops rows newer than
the checkpoint so no row is duplicated. W&B never needs a login or the network: ``mode=offline``
(default) stores the run under ``<run_dir>/wandb`` for a later ``wandb sync``.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

METRIC_COLUMNS = (
    "frames", "episodes", "updates", "epsilon", "loss", "q_mean", "grad_norm",
    "train_total_time_mean", "train_return_mean", "train_stress_above_share",
    "eval_total_time_mean", "eval_total_time_p95", "eval_return_mean", "eval_final_stress_mean",
    "eval_steps_above_share", "eval_rests_mean",
)
# the weight average (train.weight_average_from), validated on the same folders: only in the
# files of runs that average
AVERAGE_COLUMNS = ("eval_avg_total_time_mean", "eval_avg_total_time_p95", "eval_avg_return_mean")


class RunLogger:
    def __init__(self, run_dir: str | Path, logger_cfg: Mapping[str, Any], run_cfg: dict,
                 run_name: str, resume: bool = False, average_columns: bool = False):
        self.run_dir = Path(run_dir)
        self.csv_path = self.run_dir / "metrics.csv"
        self.backend = logger_cfg.get("backend", "none")
        if self.backend not in ("wandb", "csv", "none"):
            raise ValueError(f"logger.backend: expected wandb, csv or none, got {self.backend!r}")
        new_file = not (resume and self.csv_path.exists())
        self._f = open(self.csv_path, "w" if new_file else "a", newline="")
        # a resumed run keeps the header its file was started with (written by an older version,
        # it may lack newer columns): rows must match the header they are appended under
        columns = METRIC_COLUMNS + (AVERAGE_COLUMNS if average_columns else ())
        fieldnames = columns if new_file else _header(self.csv_path) or columns
        self._w = csv.DictWriter(self._f, fieldnames=fieldnames, extrasaction="ignore")
        if new_file:
            self._w.writeheader()
            self._f.flush()
        self.wandb_run = None
        if self.backend == "wandb" and logger_cfg.get("mode", "offline") != "disabled":
            self.wandb_run = init_wandb(self.run_dir, logger_cfg, run_cfg, run_name)

    def log(self, row: Mapping[str, Any]) -> None:
        clean = {k: _fmt(v) for k, v in row.items() if k in self._w.fieldnames}
        self._w.writerow(clean)
        self._f.flush()
        if self.wandb_run is not None:
            data = {k: v for k, v in row.items() if k != "frames" and v is not None}
            self.wandb_run.log(data, step=int(row["frames"]))

    def log_summary(self, summary: Mapping[str, Any]) -> None:
        if self.wandb_run is not None:
            for k, v in summary.items():
                self.wandb_run.summary[k] = v

    def close(self) -> None:
        self._f.close()
        if self.wandb_run is not None:
            import wandb

            self.wandb_run.finish()
            self.wandb_run = None
            # finish() can return before the service process has flushed an offline run to
            # disk; tearing the service down waits for it (each Hydra job is its own W&B run)
            wandb.teardown()

    @staticmethod
    def truncate_after(csv_path: str | Path, frames: int) -> int:
        """Keep only rows with ``frames <= frames`` (atomic rewrite); return rows kept."""
        csv_path = Path(csv_path)
        if not csv_path.exists():
            return 0
        with open(csv_path, newline="") as f:
            reader = csv.DictReader(f)
            fieldnames = reader.fieldnames or list(METRIC_COLUMNS + AVERAGE_COLUMNS)
            rows, last = [], -1
            for r in reader:
                # a torn or garbled row (power loss, full disk) ends the trusted part of the file
                try:
                    fr = int(float(r.get("frames") or "nan"))
                except (ValueError, OverflowError):
                    break
                if fr <= last or fr > frames or None in r.values():
                    break
                rows.append(r)
                last = fr
        tmp = csv_path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fieldnames, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, csv_path)
        return len(rows)


def _header(csv_path: Path) -> list[str]:
    with open(csv_path, newline="") as f:
        return next(csv.reader(f), [])


def _fmt(v: Any) -> Any:
    if isinstance(v, float) and math.isfinite(v):
        return f"{v:.6g}"
    return v


def init_wandb(run_dir: Path, cfg: Mapping[str, Any], run_cfg: dict, run_name: str):
    os.environ.setdefault("WANDB_SILENT", "true")
    import wandb

    mode = cfg.get("mode", "offline")
    if mode not in ("offline", "online"):
        raise ValueError(f"logger.mode: expected offline, online or disabled, got {mode!r}")
    return wandb.init(
        project=cfg.get("project", "hrc_torchrl"), entity=cfg.get("entity"),
        group=cfg.get("group"), job_type=cfg.get("job_type", "train"),
        tags=list(cfg.get("tags") or []), name=run_name, config=run_cfg,
        dir=str(run_dir), mode=mode, reinit="finish_previous",
        settings=wandb.Settings(console="off", x_disable_stats=True),
    )


class TimingsLog:
    """``timings.csv``: speeds and wall time per metrics row (kept out of ``metrics.csv`` so that
    it stays deterministic). A resumed run appends to its file."""

    HEADER = ("frames", "collect_sps", "update_sps", "wall_s")

    def __init__(self, path: str | Path, resume: bool = False):
        path = Path(path)
        new_file = not (resume and path.exists())
        self._f = open(path, "w" if new_file else "a", newline="")
        self._w = csv.writer(self._f)
        if new_file:
            self._w.writerow(self.HEADER)

    def log(self, frames: int, collect_sps: float, update_sps: float | None,
            wall_s: float) -> None:
        """Frames/s collected and gradient steps/s of the last batch, seconds since the start."""
        self._w.writerow([frames, f"{collect_sps:.1f}",
                          f"{update_sps:.1f}" if update_sps else "", f"{wall_s:.2f}"])
        self._f.flush()

    def close(self) -> None:
        self._f.close()
