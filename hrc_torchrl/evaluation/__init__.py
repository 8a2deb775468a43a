"""Evaluation on common random numbers (docs/model.md §6): running schedulers (:mod:`.runner`),
statistics (:mod:`.metrics`), the report (:mod:`.report`), figures (:mod:`.figures`) and atomic
result files (:mod:`hrc_torchrl.files`)."""

from hrc_torchrl.evaluation.metrics import (
    boxplot_outliers,
    clairvoyant_gap,
    cvar,
    iteration_profile,
    paired_difference,
    summary,
)
from hrc_torchrl.evaluation.runner import (
    EpisodeResults,
    run_bound,
    run_gantt,
    run_scheduler,
    sample_folders,
)
from hrc_torchrl.files import atomic_write, write_csv, write_json, write_text

__all__ = [
    "EpisodeResults", "atomic_write", "boxplot_outliers", "clairvoyant_gap", "cvar",
    "iteration_profile", "paired_difference", "run_bound", "run_gantt", "run_scheduler",
    "sample_folders", "summary", "write_csv", "write_json", "write_text",
]
