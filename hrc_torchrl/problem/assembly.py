"""The problem definition: an assembly (one folder) as validated, typed data.

An assembly is a set of tasks, each doable by the cobot, the operator or both ("common"), with a
deterministic cobot time, the operator's nominal mean and measured sd (minutes), and optional
precedence pairs ``(before, after)``. It is loaded from YAML (``conf/assemblies/*.yaml``) and
validated at load time: every problem is reported as an :class:`AssemblyError` that names the
field and the bad value.

Internally tasks are indexed ``0..T-1`` in increasing id order; the environment's action
``k >= 1`` means task index ``k - 1`` (for the default folder, action ``k`` is task id ``k``).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from hrc_torchrl.errors import (
    AssemblyError,
    check_minutes,
    short_repr,
)

COBOT, OPERATOR = 0, 1
AGENT_NAMES = ("cobot", "operator")

MAX_TASK_ID = 10**9


@dataclass(frozen=True)
class Task:
    """One task. Times in minutes; ``None`` where the agent cannot do the task."""

    id: int
    cobot_time: float | None
    operator_mean: float | None
    operator_sd: float | None

    @property
    def cobot_ok(self) -> bool:
        return self.cobot_time is not None

    @property
    def operator_ok(self) -> bool:
        return self.operator_mean is not None


@dataclass(frozen=True)
class Assembly:
    """A validated assembly. ``tasks`` are sorted by id; ``precedence`` holds index pairs.

    Invariants (checked by :meth:`from_dict`): ids unique and positive; every task doable by at
    least one agent; times positive and finite; sds non-negative; precedence acyclic and on known
    ids.
    """

    name: str
    tasks: tuple[Task, ...]
    precedence: tuple[tuple[int, int], ...] = ()
    measured_sd_default: float = 0.1

    # ---- views --------------------------------------------------------------------------------
    @property
    def num_tasks(self) -> int:
        return len(self.tasks)

    @property
    def task_ids(self) -> tuple[int, ...]:
        return tuple(t.id for t in self.tasks)

    @property
    def cobot_tasks(self) -> tuple[int, ...]:
        """Indices of tasks the cobot may do."""
        return tuple(i for i, t in enumerate(self.tasks) if t.cobot_ok)

    @property
    def operator_tasks(self) -> tuple[int, ...]:
        """Indices of tasks the operator may do."""
        return tuple(i for i, t in enumerate(self.tasks) if t.operator_ok)

    @property
    def common_tasks(self) -> tuple[int, ...]:
        return tuple(i for i, t in enumerate(self.tasks) if t.cobot_ok and t.operator_ok)

    def index_of(self, task_id: int) -> int:
        for i, t in enumerate(self.tasks):
            if t.id == task_id:
                return i
        raise AssemblyError(f"unknown task id {task_id!r}; known ids: {list(self.task_ids)}")

    def operator_means(self) -> list[float]:
        """Operator means per task index (NaN where the operator cannot do the task)."""
        return [t.operator_mean if t.operator_ok else math.nan for t in self.tasks]

    def operator_sds(self) -> list[float]:
        """Measured operator sds per task index; ``measured_sd_default`` where none was measured."""
        out = []
        for t in self.tasks:
            if not t.operator_ok:
                out.append(math.nan)
            else:
                out.append(self.measured_sd_default if t.operator_sd is None else t.operator_sd)
        return out

    def cobot_times(self) -> list[float]:
        return [t.cobot_time if t.cobot_ok else math.nan for t in self.tasks]

    # ---- identity -----------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The assembly as the plain mapping :meth:`from_dict` reads (``from_dict(a.to_dict())``
        equals ``a``); precedence as task-id pairs."""
        tasks = []
        for t in self.tasks:
            row: dict[str, Any] = {"id": t.id, "agents": [n for n, ok in zip(
                AGENT_NAMES, (t.cobot_ok, t.operator_ok), strict=True) if ok]}
            if t.cobot_ok:
                row["cobot_time"] = t.cobot_time
            if t.operator_ok:
                row["operator_mean"] = t.operator_mean
                row["operator_sd"] = t.operator_sd
            tasks.append(row)
        ids = self.task_ids
        return {"name": self.name, "measured_sd_default": self.measured_sd_default,
                "tasks": tasks, "precedence": [[ids[a], ids[b]] for a, b in self.precedence]}

    def content_hash(self) -> str:
        """12 hex digits of the SHA-256 of the canonical content (name excluded): two runs share
        it exactly when they simulated the same tasks, agents, times and precedence."""
        body = {k: v for k, v in self.to_dict().items() if k != "name"}
        text = json.dumps(body, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    @property
    def identity(self) -> dict[str, Any]:
        """``{"name", "hash", "num_tasks"}``: what runs record and ``compare`` groups by."""
        return {"name": self.name, "hash": self.content_hash(), "num_tasks": self.num_tasks}

    # ---- loading ------------------------------------------------------------------------------
    @classmethod
    def from_yaml(cls, path: str | Path) -> Assembly:
        path = Path(path)
        if not path.is_file():
            raise AssemblyError(f"assembly file not found: {str(path)!r}")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise AssemblyError(f"assembly file {str(path)!r} is unreadable: {exc}") from None
        try:
            data = yaml.safe_load(text)
        except Exception as exc:  # YAMLError, and what PyYAML's constructors let through:
            # ValueError (month 13, 5000-digit ints), RecursionError (deep nesting), ...
            raise AssemblyError(f"assembly file {str(path)!r} is not valid YAML: "
                                f"{_yaml_problem(exc)}") from None
        return cls.from_dict(data, source=str(path), in_file=True)

    @classmethod
    def from_dict(cls, data: Any, source: str = "assembly", in_file: bool = False) -> Assembly:
        """Validate a plain mapping (as loaded from YAML or an OmegaConf container).

        Errors name the bad field as ``<source>.tasks[id=3].cobot_time`` (a config key), or as
        ``<file>: tasks[id=3].cobot_time`` when ``in_file`` (``source`` is then a file path)."""
        err = AssemblyError
        field = f"{source}: " if in_file else f"{source}."
        if not isinstance(data, Mapping):
            raise err(f"{source}: expected a mapping with a 'tasks' list, got {type(data).__name__}")
        unknown = set(data) - {"name", "tasks", "precedence", "measured_sd_default"}
        if unknown:
            raise err(f"{source}: unknown top-level key(s) {_keys(unknown)}; expected name, tasks, "
                      "precedence, measured_sd_default")
        name = data.get("name", "assembly")
        if not isinstance(name, str):
            raise err(f"{field}name: expected a string, got {short_repr(name)}")
        sd_default = check_minutes(f"{field}measured_sd_default",
                                   data.get("measured_sd_default", 0.1), allow_zero=True, error=err)
        raw_tasks = data.get("tasks")
        if not isinstance(raw_tasks, Sequence) or isinstance(raw_tasks, (str, bytes)):
            raise err(f"{field}tasks: expected a non-empty list of tasks, got "
                      f"{short_repr(raw_tasks)}")
        if len(raw_tasks) == 0:
            raise err(f"{field}tasks: expected a non-empty list of tasks, got an empty list")

        tasks: list[Task] = []
        seen: set[int] = set()
        allowed_keys = {"id", "agents", "cobot_time", "operator_mean", "operator_sd", "operator_n"}
        for k, rt in enumerate(raw_tasks):
            where = f"{field}tasks[{k}]"
            if not isinstance(rt, Mapping):
                raise err(f"{where}: expected a mapping, got {short_repr(rt)}")
            extra = set(rt) - allowed_keys
            if extra:
                raise err(f"{where}: unknown key(s) {_keys(extra)}; expected {sorted(allowed_keys)}")
            tid = rt.get("id")
            if not isinstance(tid, int) or isinstance(tid, bool) or not 1 <= tid <= MAX_TASK_ID:
                raise err(f"{where}.id: expected a positive integer <= {MAX_TASK_ID}, got "
                          f"{short_repr(tid)}")
            if tid in seen:
                raise err(f"{where}.id: duplicate task id {tid}")
            seen.add(tid)
            where = f"{field}tasks[id={tid}]"
            agents = rt.get("agents")
            if (not isinstance(agents, Sequence) or isinstance(agents, (str, bytes))
                    or any(a not in AGENT_NAMES for a in agents)):
                raise err(f"{where}.agents: expected a list drawn from {list(AGENT_NAMES)}, "
                          f"got {short_repr(agents)}")
            if len(agents) == 0:
                raise err(f"{where}.agents: task {tid} can be done by no agent (empty list)")
            cobot_ok, op_ok = "cobot" in agents, "operator" in agents
            ct = rt.get("cobot_time")
            if cobot_ok:
                if ct is None:
                    raise err(f"{where}.cobot_time: the cobot may do task {tid} but it has no "
                              "cobot_time")
                ct = check_minutes(f"{where}.cobot_time", ct, error=err)
            elif ct is not None:
                raise err(f"{where}.cobot_time: given ({short_repr(ct)}) but the cobot may not do "
                          f"task {tid}")
            om, osd = rt.get("operator_mean"), rt.get("operator_sd")
            if op_ok:
                if om is None:
                    raise err(f"{where}.operator_mean: the operator may do task {tid} but it has "
                              "no operator_mean")
                om = check_minutes(f"{where}.operator_mean", om, error=err)
                if osd is not None:
                    osd = check_minutes(f"{where}.operator_sd", osd, allow_zero=True, error=err)
            elif om is not None:
                raise err(f"{where}.operator_mean: given ({short_repr(om)}) but the operator may "
                          f"not do task {tid}")
            elif osd is not None:
                raise err(f"{where}.operator_sd: given ({short_repr(osd)}) but the operator may "
                          f"not do task {tid}")
            n = rt.get("operator_n")
            if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 0):
                raise err(f"{where}.operator_n: expected a non-negative integer, got "
                          f"{short_repr(n)}")
            tasks.append(Task(tid, ct if cobot_ok else None, om if op_ok else None,
                              osd if op_ok else None))
        tasks.sort(key=lambda t: t.id)
        index = {t.id: i for i, t in enumerate(tasks)}

        raw_prec = data.get("precedence") or []
        if not isinstance(raw_prec, Sequence) or isinstance(raw_prec, (str, bytes)):
            raise err(f"{field}precedence: expected a list of [before, after] pairs, "
                      f"got {short_repr(raw_prec)}")
        prec: list[tuple[int, int]] = []
        for k, pair in enumerate(raw_prec):
            where = f"{field}precedence[{k}]"
            if (not isinstance(pair, Sequence) or isinstance(pair, (str, bytes)) or len(pair) != 2):
                raise err(f"{where}: expected a [before, after] pair, got {short_repr(pair)}")
            a, b = pair
            for v in (a, b):
                # ints only: a list is unhashable, 1.0 == 1 would pass for a task id
                if not isinstance(v, int) or isinstance(v, bool) or v not in index:
                    raise err(f"{where}: unknown task id {short_repr(v)}; known ids: "
                              f"{_ids(index)}")
            if a == b:
                raise err(f"{where}: a task cannot precede itself ({a!r})")
            prec.append((index[a], index[b]))
        cycle = _find_cycle(len(tasks), prec)
        if cycle:
            ids = " -> ".join(str(tasks[i].id) for i in cycle)
            raise err(f"{field}precedence: precedence cycle {ids}")
        return cls(name=name, tasks=tuple(tasks), precedence=tuple(sorted(set(prec))),
                   measured_sd_default=sd_default)


def _keys(keys: set) -> str:
    """Unknown keys for a message, sorted whatever their types (YAML keys need not be strings)."""
    return short_repr(sorted(keys, key=lambda k: (type(k).__name__, short_repr(k))))


def _ids(ids) -> str:
    ids = sorted(ids)
    return str(ids) if len(ids) <= 64 else f"{str(ids[:64])[:-1]}, ... ({len(ids)} ids)]"


def _find_cycle(n: int, edges: Sequence[tuple[int, int]]) -> list[int] | None:
    """Return one cycle (as a closed list of nodes) of the directed graph, or None."""
    succ: list[list[int]] = [[] for _ in range(n)]
    for a, b in edges:
        succ[a].append(b)
    state = [0] * n  # 0 new, 1 on stack, 2 done
    for root in range(n):
        if state[root]:
            continue
        stack = [(root, iter(succ[root]))]
        path = [root]
        state[root] = 1
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                state[node] = 2
                stack.pop()
                path.pop()
            elif state[nxt] == 1:
                return path[path.index(nxt):] + [nxt]
            elif state[nxt] == 0:
                state[nxt] = 1
                stack.append((nxt, iter(succ[nxt])))
                path.append(nxt)
    return None


def _yaml_problem(exc: Exception) -> str:
    """One line for a YAML error: what is wrong and where (PyYAML's messages span lines)."""
    mark = getattr(exc, "problem_mark", None)
    what = getattr(exc, "problem", None) or str(exc).splitlines()[0] if str(exc) else \
        type(exc).__name__
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return " ".join(f"{what}{where}".split())[:300]


def default_conf_dir() -> Path:
    """The repository's ``conf/`` directory (the Hydra config root)."""
    return Path(__file__).resolve().parents[2] / "conf"


def load_assembly(name_or_path: str | Path) -> Assembly:
    """Load ``conf/assemblies/<name>.yaml`` by name, or any YAML file by path (``.yaml``/``.yml``)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        return Assembly.from_yaml(p)
    candidate = default_conf_dir() / "assemblies" / f"{name_or_path}.yaml"
    if not candidate.is_file():
        known = sorted(f.stem for f in (default_conf_dir() / "assemblies").glob("*.yaml"))
        raise AssemblyError(f"unknown assembly {str(name_or_path)!r}; expected a YAML path or one "
                            f"of {known}")
    return Assembly.from_yaml(candidate)
