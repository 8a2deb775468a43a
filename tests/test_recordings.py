"""The recorded-executions CSV: loader validation (one line naming line and column, nothing
partially loaded), writer round trip, the shipped synthetic example."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from hrc_torchrl.problem.assembly import COBOT, OPERATOR, Assembly
from hrc_torchrl.problem.recordings import (
    RecordingError,
    load_recordings,
    parse_recordings,
    recordings_from_times,
    write_recordings,
)

ROOT = Path(__file__).resolve().parents[1]
SMALL = ROOT / "tests" / "data" / "recorded_small.csv"
HEADER = "operator,folder,task,duration_min\n"


def test_small_file_loads_exactly(folder_assembly: Assembly) -> None:
    rec = load_recordings(SMALL, folder_assembly)
    assert rec.num_rows == 7 and rec.operators == ("A", "B")
    assert rec.columns == ("operator", "folder", "task", "duration_min", "start_min", "agent",
                           "stress")
    assert rec.operator.tolist() == [0, 0, 0, 0, 0, 1, 1]
    assert rec.folder.tolist() == [0, 0, 0, 0, 1, 0, 0]
    assert rec.task.tolist() == [folder_assembly.index_of(t) for t in (1, 4, 11, 7, 1, 14, 7)]
    assert rec.duration.tolist() == [0.51, 1.02, 0.47, 0.35, 0.49, 0.95, 0.37]
    assert rec.agent.tolist() == [OPERATOR, OPERATOR, COBOT, OPERATOR, OPERATOR, OPERATOR, COBOT]
    assert np.isnan(rec.stress[[2, 3, 5, 6]]).all() and rec.stress[1] == 0.01
    assert np.isnan(rec.start[5]) and rec.start[3] == 1.53
    assert rec.folders("A").tolist() == [0, 1] and rec.folders(1).tolist() == [0]
    times = rec.operator_times()  # [E, F, T]
    assert times.shape == (2, 2, folder_assembly.num_tasks) and times.dtype == torch.float32
    assert int(torch.isfinite(times).sum()) == 5  # the operator's 5 executions, cobot rows out
    assert float(times[0, 0, folder_assembly.index_of(4)]) == pytest.approx(1.02)
    assert math.isnan(float(times[1, 0, folder_assembly.index_of(7)]))  # done by the cobot
    assert rec.summary().startswith("7 rows, 2 operators, 3 folders, 5 operator executions")


def test_writer_round_trip(folder_assembly: Assembly, tmp_path: Path) -> None:
    rec = load_recordings(SMALL, folder_assembly)
    out = write_recordings(tmp_path / "again.csv", rec, comments=["synthetic"])
    again = load_recordings(out, folder_assembly)
    for name in ("operator", "folder", "task", "duration", "agent", "start", "stress"):
        np.testing.assert_array_equal(getattr(again, name), getattr(rec, name), err_msg=name)
    assert again.operators == rec.operators and again.columns == rec.columns
    assert out.read_text().startswith("# synthetic\noperator,folder,task,duration_min,")


def test_from_times_keeps_finite_operator_entries(folder_assembly: Assembly) -> None:
    t = torch.full((2, 3, folder_assembly.num_tasks), 0.5, dtype=torch.float64)
    t[0, 1, folder_assembly.index_of(4)] = math.nan
    rec = recordings_from_times(folder_assembly, t)
    k = len(folder_assembly.operator_tasks)
    assert rec.num_rows == 2 * 3 * k - 1 and rec.operators == ("op01", "op02")
    assert torch.equal(torch.isfinite(rec.operator_times()),
                       torch.isfinite(t) & torch.tensor([x.operator_ok
                                                         for x in folder_assembly.tasks]))


def test_bom_whitespace_comments_and_blank_lines(folder_assembly: Assembly) -> None:
    text = ("\ufeff# a comment\n\n operator , folder,task , duration_min \n"
            "  op 1 , 0 , 4 , 1.0 \n\n# another\nop 1,1,4,0.9\r\n")
    rec = parse_recordings(text, folder_assembly)
    assert rec.operators == ("op 1",) and rec.duration.tolist() == [1.0, 0.9]
    assert rec.folder.tolist() == [0, 1]


@pytest.mark.parametrize("body,where,what", [
    ("", "", "empty file"),
    ("# only a comment\n\n", "", "empty file"),
    (HEADER, "line 1", "no rows"),
    ("operator,folder,task\nA,0,1\n", "line 1, column duration_min", "required column missing"),
    ("operator,folder,task,duration_min,colour\nA,0,1,0.5,red\n", "line 1, column colour",
     "unknown column"),
    ("operator;folder;task;duration_min\nA;0;1;0.5\n",
     "line 1, column operator;folder;task;duration_min", "';'-separated"),
    ("operator\tfolder\ttask\tduration_min\nA\t0\t1\t0.5\n",  # whitespace shown as one space
     "line 1, column operator folder task duration_min", "'\\t'-separated"),
    ("operator,folder,task,duration_min,task\nA,0,1,0.5,1\n", "line 1, column task", "twice"),
    (HEADER + "A,0,1,0.5\nA,0,2\n", "line 3", "3 cells, expected 4"),
    (HEADER + "A,0,1,0.5\n,1,1,0.5\n", "line 3, column operator", "empty"),
    (HEADER + "A,-1,1,0.5\n", "line 2, column folder", "'-1'"),
    (HEADER + "A,1.0,1,0.5\n", "line 2, column folder", "'1.0'"),
    (HEADER + "A,x,1,0.5\n", "line 2, column folder", "integer"),
    (HEADER + "A,0,99,0.5\n", "line 2, column task", "unknown task id 99"),
    (HEADER + "A,0,15,0.5\n", "line 2, column task", "operator cannot do task 15"),
    ("operator,folder,task,duration_min,agent\nA,0,1,0.5,cobot\n", "line 2, column task",
     "cobot cannot do task 1"),
    ("operator,folder,task,duration_min,agent\nA,0,7,0.5,robot\n", "line 2, column agent",
     "'robot'"),
    (HEADER + "A,0,1,-0.5\n", "line 2, column duration_min", "-0.5"),
    (HEADER + "A,0,1,0\n", "line 2, column duration_min", "positive"),
    (HEADER + "A,0,1,nan\n", "line 2, column duration_min", "finite"),
    (HEADER + "A,0,1,inf\n", "line 2, column duration_min", "finite"),
    (HEADER + "A,0,1,0.5 min\n", "line 2, column duration_min", "'0.5 min'"),
    (HEADER + "A,0,1,0.5\nA,0,2,0.7\nA,0,1,0.6\n", "line 4, column task",
     "duplicate execution of task 1 in folder 0 of operator 'A' (first on line 2)"),
    ("operator,folder,task,duration_min,agent\nA,0,7,0.5,operator\nA,0,7,0.4,cobot\n",
     "line 3, column task", "duplicate"),
    ("operator,folder,task,duration_min,stress\nA,0,1,0.5,-1\n", "line 2, column stress",
     "non-negative"),
    ("operator,folder,task,duration_min,start_min\nA,0,1,0.5,abc\n", "line 2, column start_min",
     "'abc'"),
    (HEADER + 'A,0,1,"0.5\n', "line 2", "not valid CSV"),
    (HEADER + "A,0,1,30.3\nA,0,2,41.3\nA,0,4,61.7\n", ", column duration_min",
     "looks like seconds; durations must be minutes"),
])
def test_bad_files_fail_with_one_line(folder_assembly: Assembly, tmp_path: Path, body: str,
                                      where: str, what: str) -> None:
    path = tmp_path / "rec.csv"
    path.write_text(body, encoding="utf-8")
    with pytest.raises(RecordingError) as info:
        load_recordings(path, folder_assembly)
    msg = str(info.value)
    sep = " " if where.startswith("line") else ""
    assert "\n" not in msg and msg.startswith(f"{path}{sep}{where}:"), msg
    assert what in msg, msg


def test_unreadable_files(folder_assembly: Assembly, tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="file not found"):
        load_recordings(tmp_path / "missing.csv", folder_assembly)
    bad = tmp_path / "latin1.csv"
    bad.write_bytes(HEADER.encode() + "Jos\xe9,0,1,0.5\n".encode("latin-1"))
    with pytest.raises(RecordingError, match="not UTF-8"):
        load_recordings(bad, folder_assembly)
    nul = tmp_path / "nul.csv"
    nul.write_bytes(HEADER.encode() + b"A,0,1,0.5\x00\n")
    with pytest.raises(RecordingError, match="NUL"):
        load_recordings(nul, folder_assembly)


def test_minutes_near_nominal_are_not_taken_for_seconds(folder_assembly: Assembly) -> None:
    """Slow operators (10x nominal) pass; the check is on the median ratio (> 20)."""
    rec = parse_recordings(HEADER + "A,0,1,5.0\nA,0,2,7.0\nA,0,4,400\n", folder_assembly)
    assert rec.num_rows == 3


def test_synthetic_example_is_valid_and_regenerable(folder_assembly: Assembly,
                                                     tmp_path: Path) -> None:
    """examples/recorded_synthetic.csv loads, is marked synthetic, and is exactly what
    examples/make_synthetic_recordings.py writes."""
    import runpy

    shipped = ROOT / "examples" / "recorded_synthetic.csv"
    rec = load_recordings(shipped, folder_assembly)
    assert rec.num_operators == 6 and rec.num_rows > 1000
    assert {len(rec.folders(e)) for e in range(6)} == {20}
    assert shipped.read_text().startswith("# SYNTHETIC")
    assert int(torch.isnan(rec.operator_times()[..., list(folder_assembly.operator_tasks)])
               .sum()) > 0  # incomplete, as real recordings are
    script = runpy.run_path(str(ROOT / "examples" / "make_synthetic_recordings.py"))
    out = script["main"](str(tmp_path / "again.csv"))
    assert out.read_bytes() == shipped.read_bytes()
    # another population (to check schedulers on operators unlike their prior)
    other = script["main"](str(tmp_path / "other.csv"), operators=4, folders=3, seed=5,
                           model={"sd_operator": 0.3})
    rec = load_recordings(other, folder_assembly)
    assert rec.num_operators == 4 and {len(rec.folders(e)) for e in range(4)} == {3}
    assert "defaults but sd_operator=0.3" in other.read_text().splitlines()[1]
