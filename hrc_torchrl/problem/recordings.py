"""Recorded task executions as data: the CSV format, its validating loader and its writer.

Format (docs/populations.md): UTF-8 text (a byte-order mark is ignored), comma-separated, one
header line, then one line per task execution. Lines that are blank or whose first non-blank
character is ``#`` are comments, skipped anywhere. Cells are stripped of surrounding blanks;
quoted cells follow the ``csv`` module's rules, but a cell may not span lines.

==============  ========  =====================================================================
column          required  meaning
==============  ========  =====================================================================
operator        yes       operator id (any non-empty string)
folder          yes       folder index in recorded order for that operator (integer >= 0)
task            yes       task id of the assembly
duration_min    yes       duration in minutes (finite, > 0)
start_min       no        start time in minutes from the start of the folder (finite, >= 0)
agent           no        ``cobot`` or ``operator`` (default ``operator``)
stress          no        the operator's stress when the task started (finite, >= 0)
==============  ========  =====================================================================

Columns may come in any order; an optional column may leave cells empty (missing values). Each
``(operator, folder, task)`` occurs at most once (a task is done once per folder, by one agent).
Every problem fails the whole load with one :class:`RecordingError` line naming the file, the
line number (the header is line 1 unless preceded by comments) and the column; nothing is
partially loaded.
"""

from __future__ import annotations

import csv
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hrc_torchrl.errors import MAX_MINUTES, MIN_MINUTES, short_repr
from hrc_torchrl.files import atomic_write
from hrc_torchrl.problem.assembly import AGENT_NAMES, COBOT, OPERATOR, Assembly

REQUIRED = ("operator", "folder", "task", "duration_min")
OPTIONAL = ("start_min", "agent", "stress")
COLUMNS = REQUIRED + OPTIONAL
# Median of duration / nominal time above this: the file is most likely in seconds (x60).
SECONDS_RATIO = 20.0
MAX_FOLDER = 10**6


class RecordingError(ValueError):
    """A recorded-executions file is invalid; the message names the line and the column."""


@dataclass(frozen=True, eq=False)
class Recordings:
    """Validated task executions, one entry per row in file order (``N`` rows).

    Arrays (numpy, length ``N``): ``operator`` (int64, index into :attr:`operators`), ``folder``
    (int64 >= 0), ``task`` (int64, task *index* 0..T-1 of :attr:`assembly`), ``duration``
    (float64 minutes, > 0), ``agent`` (int8, ``COBOT``/``OPERATOR``), ``start`` and ``stress``
    (float64, NaN where missing). ``columns`` lists the columns the file had.
    Invariants: ``(operator, folder, task)`` unique; the agent may do the task.
    """

    assembly: Assembly
    operators: tuple[str, ...]
    operator: np.ndarray
    folder: np.ndarray
    task: np.ndarray
    duration: np.ndarray
    agent: np.ndarray
    start: np.ndarray
    stress: np.ndarray
    columns: tuple[str, ...] = REQUIRED
    source: str = "recordings"

    @property
    def num_rows(self) -> int:
        return int(self.duration.shape[0])

    @property
    def num_operators(self) -> int:
        return len(self.operators)

    def folders(self, operator: int | str) -> np.ndarray:
        """Sorted folder indices recorded for ``operator`` (its index or its id)."""
        e = self.operators.index(operator) if isinstance(operator, str) else int(operator)
        return np.unique(self.folder[self.operator == e])

    def operator_rows(self) -> np.ndarray:
        """Boolean mask ``[N]`` of the operator's executions (``agent == operator``)."""
        return self.agent == OPERATOR

    def operator_times(self) -> torch.Tensor:
        """Operator durations ``[E, F, T]`` float32 (minutes): operator ``e`` (in
        :attr:`operators` order), folder index ``f`` (``F`` = the largest index + 1), task index;
        NaN where nothing was recorded (missing task or folder, cobot execution)."""
        f_max = int(self.folder.max()) + 1 if self.num_rows else 0
        out = np.full((self.num_operators, f_max, self.assembly.num_tasks), np.nan)
        m = self.operator_rows()
        out[self.operator[m], self.folder[m], self.task[m]] = self.duration[m]
        return torch.from_numpy(out).to(torch.float32)

    def summary(self) -> str:
        """One line: rows, operators, folders, operator rows, missing operator entries."""
        m = self.operator_rows()
        n_folders = len({(int(e), int(f)) for e, f in zip(self.operator, self.folder,
                                                           strict=True)})
        expected = n_folders * len(self.assembly.operator_tasks)
        return (f"{self.num_rows} rows, {self.num_operators} operators, {n_folders} folders, "
                f"{int(m.sum())} operator executions ({expected - int(m.sum())} of {expected} "
                "operator-task entries not recorded by the operator)")


def _fail(source: str, line: int | None, column: str | None, what: str) -> RecordingError:
    where = source + (f" line {line}" if line is not None else "")
    where += f", column {column}" if column else ""
    return RecordingError(" ".join(f"{where}: {what}".split()))


def load_recordings(path: str | os.PathLike, assembly: Assembly) -> Recordings:
    """Read and validate a recorded-executions CSV (see the module docstring) against
    ``assembly``. Raises :class:`RecordingError` (one line: file, line, column, value, what was
    expected) on the first problem; returns only a fully valid :class:`Recordings`."""
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise _fail(src, None, None, "file not found")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except OSError as exc:
        raise _fail(src, None, None, f"unreadable ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise _fail(src, None, None, f"not UTF-8 text (byte {exc.start})") from None
    return parse_recordings(text, assembly, source=src)


def parse_recordings(text: str, assembly: Assembly, *, source: str = "recordings") -> Recordings:
    """:func:`load_recordings` on the text of a file (a leading BOM is dropped)."""
    text = text.removeprefix("\ufeff")
    if "\x00" in text:
        raise _fail(source, None, None, "contains NUL bytes; expected CSV text")
    lines = [(n, ln) for n, ln in enumerate(text.splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise _fail(source, None, None, f"empty file; expected a header line "
                                        f"{','.join(REQUIRED)}[,{','.join(OPTIONAL)}] and rows")
    head_no, head = lines[0]
    header = [c.strip() for c in _cells(source, head_no, head)]
    if any(c == "" for c in header):
        raise _fail(source, head_no, None, f"empty column name in the header {short_repr(head)}")
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise _fail(source, head_no, dup[0], "column appears twice in the header")
    extra = [c for c in header if c not in COLUMNS]
    if extra:
        sep = next((s for s in (";", "\t") if len(header) == 1 and s in header[0]), None)
        hint = "" if sep is None else (f" (the header is {sep!r}-separated, as a spreadsheet "
                                        "may export it: the columns must be separated by commas)")
        raise _fail(source, head_no, extra[0], f"unknown column; expected the columns "
                                               f"{list(REQUIRED)} and optionally {list(OPTIONAL)}"
                                               f"{hint}")
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise _fail(source, head_no, missing[0], f"required column missing from the header "
                                                 f"{header}")
    rows = lines[1:]
    if not rows:
        raise _fail(source, head_no, None, "no rows after the header; expected one row per task "
                                           "execution")
    col = {c: header.index(c) for c in header}
    ids = {t.id: i for i, t in enumerate(assembly.tasks)}
    n = len(rows)
    operators: dict[str, int] = {}
    op_idx = np.empty(n, np.int64)
    folder = np.empty(n, np.int64)
    task = np.empty(n, np.int64)
    duration = np.empty(n, np.float64)
    agent = np.full(n, OPERATOR, np.int8)
    start = np.full(n, np.nan)
    stress = np.full(n, np.nan)
    seen: dict[tuple[int, int, int], int] = {}
    for r, (line_no, line) in enumerate(rows):
        cells = [c.strip() for c in _cells(source, line_no, line)]
        if len(cells) != len(header):
            raise _fail(source, line_no, None, f"{len(cells)} cells, expected {len(header)} "
                                               f"({','.join(header)})")

        def cell(name: str) -> str:
            return cells[col[name]]  # noqa: B023 (used within this iteration only)

        op = cell("operator")
        if not op:
            raise _fail(source, line_no, "operator", "empty; expected an operator id")
        e = operators.setdefault(op, len(operators))
        f = _int(source, line_no, "folder", cell("folder"), 0, MAX_FOLDER)
        tid = _int(source, line_no, "task", cell("task"), None, None)
        if tid not in ids:
            raise _fail(source, line_no, "task", f"unknown task id {tid}; the assembly "
                                                 f"{assembly.name!r} has ids {list(ids)}")
        k = ids[tid]
        a = OPERATOR
        if "agent" in col and cell("agent"):
            name = cell("agent").lower()
            if name not in AGENT_NAMES:
                raise _fail(source, line_no, "agent", f"expected one of {list(AGENT_NAMES)}, got "
                                                      f"{short_repr(cell('agent'))}")
            a = AGENT_NAMES.index(name)
        t = assembly.tasks[k]
        if a == OPERATOR and not t.operator_ok:
            raise _fail(source, line_no, "task", f"the operator cannot do task {tid} in the "
                                                 f"assembly {assembly.name!r}")
        if a == COBOT and not t.cobot_ok:
            raise _fail(source, line_no, "task", f"the cobot cannot do task {tid} in the "
                                                 f"assembly {assembly.name!r}")
        d = _float(source, line_no, "duration_min", cell("duration_min"))
        if not MIN_MINUTES <= d <= MAX_MINUTES:
            raise _fail(source, line_no, "duration_min", f"expected a positive duration in "
                        f"minutes in [{MIN_MINUTES:g}, {MAX_MINUTES:g}], got {cell('duration_min')}")
        key = (e, f, k)
        if key in seen:
            raise _fail(source, line_no, "task", f"duplicate execution of task {tid} in folder "
                                                 f"{f} of operator {op!r} (first on line "
                                                 f"{seen[key]})")
        seen[key] = line_no
        for name, arr in (("start_min", start), ("stress", stress)):
            if name in col and cell(name):
                v = _float(source, line_no, name, cell(name))
                if v < 0 or v > MAX_MINUTES * 1e3:
                    raise _fail(source, line_no, name, f"expected a non-negative number, got "
                                                       f"{cell(name)}")
                arr[r] = v
        op_idx[r], folder[r], task[r], duration[r], agent[r] = e, f, k, d, a
    _check_units(source, assembly, task, duration, agent)
    return Recordings(assembly=assembly, operators=tuple(operators), operator=op_idx,
                      folder=folder, task=task, duration=duration, agent=agent, start=start,
                      stress=stress, columns=tuple(c for c in COLUMNS if c in col), source=source)


def _cells(source: str, line_no: int, line: str) -> list[str]:
    try:
        return next(csv.reader([line], strict=True))
    except csv.Error as exc:
        raise _fail(source, line_no, None, f"not valid CSV ({exc})") from None


def _int(source: str, line_no: int, column: str, s: str, lo: int | None, hi: int | None) -> int:
    # ASCII digits only: int() would also take "1_000", "+3" and non-ASCII digits
    v = int(s) if re.fullmatch(r"[0-9]{1,12}", s) else None
    if v is None or (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f" in [{lo}, {hi}]" if lo is not None else ""
        raise _fail(source, line_no, column, f"expected an integer{rng}, got {short_repr(s)}")
    return v


def _float(source: str, line_no: int, column: str, s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise _fail(source, line_no, column, f"expected a number, got {short_repr(s)}") from None
    if not math.isfinite(v):
        raise _fail(source, line_no, column, f"expected a finite number, got {short_repr(s)}")
    return v


def _check_units(source: str, assembly: Assembly, task: np.ndarray, duration: np.ndarray,
                 agent: np.ndarray) -> None:
    """Durations in seconds would be ~60x the assembly's nominal times: refuse them."""
    nominal = np.where(agent == OPERATOR, np.asarray(assembly.operator_means())[task],
                       np.asarray(assembly.cobot_times())[task])
    ratio = float(np.median(duration / nominal))
    if ratio > SECONDS_RATIO:
        raise _fail(source, None, "duration_min", f"looks like seconds; durations must be "
                    f"minutes (the median duration is {ratio:.1f} times the assembly's nominal "
                    "time; divide by 60)")


def write_recordings(path: str | os.PathLike, rec: Recordings, *,
                     comments: Sequence[str] = ()) -> Path:
    """Write ``rec`` in the format :func:`load_recordings` reads (atomically; rows in ``rec``'s
    order; the columns of ``rec.columns``; missing optional values as empty cells; durations
    with 6 decimals). ``comments`` become leading ``#`` lines."""
    ids = rec.assembly.task_ids
    cols = list(rec.columns)

    def row(r: int) -> list[str]:
        vals = {"operator": rec.operators[int(rec.operator[r])], "folder": str(int(rec.folder[r])),
                "task": str(ids[int(rec.task[r])]), "duration_min": f"{rec.duration[r]:.6f}",
                "agent": AGENT_NAMES[int(rec.agent[r])],
                "start_min": "" if math.isnan(rec.start[r]) else f"{rec.start[r]:.6f}",
                "stress": "" if math.isnan(rec.stress[r]) else f"{rec.stress[r]:.6f}"}
        return [vals[c] for c in cols]

    def write(f) -> None:
        for c in comments:
            f.write(f"# {c}\n")
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for r in range(rec.num_rows):
            w.writerow(row(r))

    return atomic_write(path, write)


def recordings_from_times(assembly: Assembly, times: torch.Tensor, *,
                          operators: Sequence[str] | None = None, source: str = "sampled"
                          ) -> Recordings:
    """Operator executions from times ``[E, F, T]`` (minutes; NaN = not recorded), e.g. drawn
    from an operator time model: operator ``e`` gets id ``operators[e]`` (default ``op01``...),
    folder ``f`` index ``f``. Only finite entries of operator tasks become rows."""
    x = times.detach().cpu().double().numpy()
    if x.ndim != 3 or x.shape[-1] != assembly.num_tasks:
        raise ValueError(f"recordings_from_times: expected times [E, F, {assembly.num_tasks}], "
                         f"got {tuple(x.shape)}")
    can = np.zeros(assembly.num_tasks, bool)
    can[list(assembly.operator_tasks)] = True
    e, f, k = np.nonzero(np.isfinite(x) & can)
    names = tuple(operators) if operators is not None else tuple(
        f"op{j + 1:02d}" for j in range(x.shape[0]))
    if len(names) != x.shape[0]:
        raise ValueError(f"recordings_from_times: {len(names)} operator ids for {x.shape[0]} "
                         "operators")
    n = e.shape[0]
    return Recordings(assembly=assembly, operators=names, operator=e.astype(np.int64),
                      folder=f.astype(np.int64), task=k.astype(np.int64),
                      duration=x[e, f, k], agent=np.full(n, OPERATOR, np.int8),
                      start=np.full(n, np.nan), stress=np.full(n, np.nan), source=source)
