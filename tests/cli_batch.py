"""Several command lines of one entry point in one child interpreter.

``python -m hrc_torchrl.<cli> ...`` spends most of a refused run's seconds importing torch,
tensordict and torchrl. :func:`run_cli_batch` starts one child process (``python
tests/cli_batch.py``) that imports the entry point once (torch and the rest with it) and
then, for each command line in turn, does what ``python -m`` does: Hydra's global state
cleared, ``sys.argv`` set to the command line, the module run afresh as ``__main__``
(``runpy.run_module``), its stdout and stderr captured, and its exit status taken from
``SystemExit`` (a normal end is 0; an uncaught exception is printed with its traceback to the
captured stderr and gives 1, as the interpreter would). Each result is a
``subprocess.CompletedProcess``, so a test reads it as it would a real process's.

What one interpreter shares between the runs (the imported modules, torch's thread count,
the warning registry, the logging set-up Hydra replaces at each run) is why this is for
refusals and short runs whose outcome does not depend on it. Output written straight to file
descriptors 1 and 2 (by C++ code, say) bypasses the capture and is not in the results. The
real process, exit status from the operating system included, is tested beside it
(``tests/test_hostile_inputs.py::test_cli_batch_gives_what_a_real_process_gives``).
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import logging
import os
import runpy
import subprocess
import sys
import traceback
from pathlib import Path

HERE = Path(__file__).resolve()


def run_cli_batch(module: str, runs: list[list[str]], *, cwd: str | Path,
                  env: dict[str, str] | None = None, timeout: float = 600
                  ) -> list[subprocess.CompletedProcess]:
    """Run ``python -m <module> <argv>`` for every argv of ``runs``, in order, in one child
    interpreter started in ``cwd`` with ``env`` (default: this one's). Returns one
    ``CompletedProcess`` per run (``args``, ``returncode``, ``stdout``, ``stderr``: text)."""
    spec = json.dumps({"module": module, "runs": [list(map(str, a)) for a in runs]})
    proc = subprocess.run([sys.executable, str(HERE)], input=spec, capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"cli_batch child failed (exit {proc.returncode}):\n"
                           f"{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return [subprocess.CompletedProcess([sys.executable, "-m", module, *argv], r["returncode"],
                                        r["stdout"], r["stderr"])
            for argv, r in zip(runs, out, strict=True)]


def _exit_status(exc: SystemExit, err: io.StringIO) -> int:
    """The interpreter's exit status for an uncaught ``SystemExit``."""
    if exc.code is None:
        return 0
    if isinstance(exc.code, int):
        return exc.code
    print(exc.code, file=err)
    return 1


def _child() -> None:
    from hydra.core.global_hydra import GlobalHydra

    spec = json.loads(sys.stdin.read())
    real_stdout = sys.stdout
    importlib.import_module(spec["module"])  # the imports, once
    results = []
    for argv in spec["runs"]:
        GlobalHydra.instance().clear()
        sys.modules.pop(spec["module"], None)  # run afresh as __main__, as `python -m` does
        sys.argv = [spec["module"], *argv]
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                runpy.run_module(spec["module"], run_name="__main__", alter_sys=True)
                code = 0
            except SystemExit as exc:
                code = _exit_status(exc, err)
            except BaseException:  # noqa: BLE001 - what the interpreter would print
                traceback.print_exc()
                code = 1
            logging.shutdown()  # flush and close the run's log handlers, as at exit
            logging.root.handlers.clear()
        results.append({"returncode": code, "stdout": out.getvalue(), "stderr": err.getvalue()})
    real_stdout.write(json.dumps(results) + "\n")
    real_stdout.flush()
    os._exit(0)  # no atexit hooks of the last run: they would write into its stdout


if __name__ == "__main__":
    _child()
