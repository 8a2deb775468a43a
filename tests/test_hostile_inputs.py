"""Hostile inputs: fuzzed assemblies and YAML files, bad overrides (in-process and on the CLI),
bad actions, bad checkpoint files.

The contract under test: a bad input fails with the project's own error (``AssemblyError`` /
``ConfigError`` / ``CheckpointError``; ``TypeError`` / ``ValueError`` for a bad action) whose
message names the offending field, before anything changes: env state and run files compare
equal before and after. A good input works: a fuzzed assembly that validates gives an env that
resets and steps with finite observations and rewards. Nothing hangs.

Hydra's own exceptions (``OverrideParseException``, ``ConfigCompositionException``,
``MissingConfigException``) are accepted for overrides that are not valid Hydra syntax or name
keys/groups that do not exist: they are raised before any config exists, name the override, and
are what every Hydra app gives for them (see ``test_syntactically_bad_overrides_fail_in_hydra``).
"""

from __future__ import annotations

import copy
import math
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from env_state import assert_same_state, snapshot
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from hrc_torchrl.config import compose_config, make_env, make_env_from_cfg
from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.learn.checkpoint import (
    CheckpointError,
    check_compatible,
    load_policy,
    read_checkpoint,
)
from hrc_torchrl.learn.settings import TrainSettings
from hrc_torchrl.problem.assembly import Assembly, default_conf_dir
from hrc_torchrl.problem.operator_models import make_operator_model
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.sim import HRCSchedulingEnv, StressConfig
from hrc_torchrl.train import train

REPO = Path(__file__).resolve().parents[1]
FOLDER_YAML = default_conf_dir() / "assemblies" / "folder.yaml"
BASE = yaml.safe_load(FOLDER_YAML.read_text())

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# the tiny training of tests/test_train.py
TINY = [
    "train.episodes=16", "env.num_envs=8", "collector.frames_per_batch=64",
    "collector.init_random_frames=128", "buffer.batch_size=32", "optim.updates_per_frame=0.25",
    "train.eval_every_frames=256", "train.eval_episodes=16", "train.final_eval_episodes=16",
    "train.progress_bar=false", "checkpointing.every_frames=128", "logger=none",
    "train.num_threads=1",
]


class _Hang(Exception):
    pass


@contextmanager
def time_limit(seconds: int) -> Iterator[None]:
    """Fail (instead of hanging the suite) if the body runs longer than ``seconds``."""
    def on_alarm(*_):
        raise _Hang(f"hung for more than {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


# ================================================================================================
# 1. fuzzed assemblies
# ================================================================================================
TASK_FIELDS = ("id", "agents", "cobot_time", "operator_mean", "operator_sd", "operator_n")
TOP_FIELDS = ("name", "tasks", "precedence", "measured_sd_default")
FIELD_RE = (r"(?P<path>\.(name|measured_sd_default|tasks|precedence)(\[(\d+|id=\d+)\])?"
            r"(\.(id|agents|cobot_time|operator_mean|operator_sd|operator_n))?)?: ")


def assert_names_field(msg: str, source: str = "assembly", in_file: bool = False) -> None:
    """The message starts with the path of the bad field (``assembly.tasks[id=3].cobot_time: ``;
    from a file: ``<file>: tasks[id=3].cobot_time: ``, the file name kept apart from the key);
    a bare ``assembly: `` / ``assembly.tasks[k]: `` only for a wrong container or unknown keys."""
    assert len(msg) < 2000, f"unbounded message ({len(msg)} chars)"
    if in_file:
        assert not msg.startswith(f"{source}."), f"the file name runs into the key: {msg!r}"
        rest = msg[len(source) + 2:] if msg.startswith(f"{source}: ") else ""
        if re.match(r"(name|measured_sd_default|tasks|precedence)\b", rest):
            msg = f"{source}.{rest}"  # compare the key path as for a config source
    m = re.match(re.escape(source) + FIELD_RE, msg)
    assert m, f"the message does not start with the field's path: {msg!r}"
    path = m.group("path") or ""
    event(f"error at {re.sub(r'[0-9]+', 'k', path) or '<root>'}")
    if path == "" or re.fullmatch(r"\.tasks\[\d+\]", path):
        assert "unknown" in msg or "expected a mapping" in msg, msg


numbers_hostile = st.sampled_from([
    math.nan, math.inf, -math.inf, 1e300, -1e300, 1e-300, 0.0, -0.0, 5e-7, 1e-6, 1e4, 10000.5,
    1e5, -1, 0, 10**9 + 1, 2**63, 10**400, -(10**400), 10**5000])
valid_times = st.floats(1e-3, 50.0, allow_nan=False, allow_infinity=False)
hostile = st.one_of(
    st.none(), st.booleans(), st.text(max_size=6), st.integers(-3, 25), numbers_hostile,
    st.floats(allow_nan=True, allow_infinity=True), valid_times,
    st.lists(st.one_of(st.integers(-2, 25), st.sampled_from(["cobot", "operator", "human"]),
                       st.none()), max_size=3),
    st.dictionaries(st.text(max_size=3), st.integers(), max_size=2),
    st.sampled_from([["cobot"], ["operator"], ["cobot", "operator"], [], ["operator"] * 2,
                     "cobot", {"cobot": 1}]),
)
task_ids = st.one_of(st.integers(-1, 23), hostile)
# a field value: a good time, a numeric edge case, or anything at all, in equal shares
field_values = st.one_of(valid_times, numbers_hostile, hostile)
WEIGHTED_FIELDS = ("cobot_time",) * 3 + ("operator_mean",) * 3 + ("operator_sd",) * 3 + (
    "agents", "agents", "id", "operator_n")


def mutate(d: dict[str, Any], data: st.DataObject) -> None:
    """One random mutation of an assembly dict, in place."""
    kind = data.draw(st.sampled_from(
        ["task_set"] * 6 + ["tasks_subset"] * 2 + ["precedence_dag"] * 2 + [
            "task_del", "task_extra", "task_replace", "top_set", "top_del", "top_extra",
            "tasks_empty", "tasks_dup", "precedence", "cycle"]), label="mutation")
    tasks = d.get("tasks")
    has_tasks = isinstance(tasks, list) and len(tasks) > 0
    if kind.startswith("task_") and not has_tasks:
        kind = "top_set"
    if kind == "task_set":
        k = data.draw(st.integers(0, len(tasks) - 1), label="task")
        if isinstance(tasks[k], dict):
            tasks[k][data.draw(st.sampled_from(WEIGHTED_FIELDS), label="field")] = \
                data.draw(field_values, label="value")
    elif kind == "task_del":
        k = data.draw(st.integers(0, len(tasks) - 1), label="task")
        if isinstance(tasks[k], dict):
            tasks[k].pop(data.draw(st.sampled_from(TASK_FIELDS), label="field"), None)
    elif kind == "task_extra":
        k = data.draw(st.integers(0, len(tasks) - 1), label="task")
        if isinstance(tasks[k], dict):
            tasks[k][data.draw(st.sampled_from(["colour", "Id", "", "agent", "1"]))] = 1
    elif kind == "task_replace":
        tasks[data.draw(st.integers(0, len(tasks) - 1), label="task")] = data.draw(hostile)
    elif kind == "top_set":
        d[data.draw(st.sampled_from(TOP_FIELDS), label="key")] = data.draw(hostile, label="value")
    elif kind == "top_del":
        d.pop(data.draw(st.sampled_from(TOP_FIELDS), label="key"), None)
    elif kind == "top_extra":
        d[data.draw(st.sampled_from(["taks", "Name", "seed", "precedences"]))] = \
            data.draw(hostile, label="value")
    elif kind == "tasks_empty":
        d["tasks"] = []
    elif kind == "tasks_subset" and has_tasks:
        keep = data.draw(st.lists(st.integers(0, len(tasks) - 1), min_size=1, max_size=6,
                                  unique=True), label="keep")
        d["tasks"] = [tasks[i] for i in sorted(keep)]
    elif kind == "tasks_dup" and has_tasks:
        tasks.append(copy.deepcopy(tasks[data.draw(st.integers(0, len(tasks) - 1))]))
    elif kind == "precedence":
        d["precedence"] = data.draw(st.lists(st.one_of(
            st.lists(task_ids, min_size=0, max_size=3), hostile), max_size=4), label="prec")
    elif kind == "precedence_dag":  # valid-looking edges low id -> high id
        pairs = data.draw(st.lists(st.tuples(st.integers(1, 20), st.integers(1, 20)),
                                   max_size=5), label="edges")
        d["precedence"] = [[min(a, b), max(a, b)] for a, b in pairs if a != b]
    elif kind == "cycle":
        ids = data.draw(st.lists(st.integers(1, 20), min_size=2, max_size=4, unique=True))
        d["precedence"] = [[a, b] for a, b in zip(ids, ids[1:] + ids[:1], strict=True)]


def assert_env_runs(asm: Assembly, kind: str, seed: int) -> None:
    """A validated assembly: an env on it resets and steps, with finite outputs."""
    model = make_operator_model(asm, {"kind": kind, "sigma": 0.2, "sigma_mode": "absolute"})
    env = HRCSchedulingEnv(Problem(asm, model, iterations=2, stress=StressConfig(enabled=True)),
                           num_envs=3, seed=seed)
    td = env.reset()
    for _ in range(3):
        live = ~td["done"].squeeze(-1)
        assert td["action_mask"][live].any(-1).all(), "a live env has no valid action"
        td = env.step(env.rand_action(td))["next"]
        assert torch.isfinite(td["observation"]).all()
        assert torch.isfinite(td["reward"]).all()
        assert torch.isfinite(td["episode", "total_time"]).all()
        assert torch.isfinite(env.op_times[:, :, list(asm.operator_tasks)]).all()


@FUZZ
@given(data=st.data())
def test_fuzzed_assembly_is_valid_or_fails_naming_the_field(data: st.DataObject) -> None:
    d = copy.deepcopy(BASE)
    for _ in range(data.draw(st.sampled_from([1, 1, 1, 2, 2, 3]), label="n_mutations")):
        mutate(d, data)
    with time_limit(20):
        try:
            asm = Assembly.from_dict(d)
        except (AssemblyError, ConfigError) as exc:
            assert_names_field(str(exc))
            return
        assert asm.num_tasks == len(d["tasks"])
        event("valid assembly: env stepped")
        assert_env_runs(asm, data.draw(st.sampled_from(["gaussian", "lognormal"])),
                        data.draw(st.integers(0, 100)))


@pytest.mark.parametrize("root", [None, 3, "tasks", [BASE], b"x", 1.5, True])
def test_non_mapping_roots(root: Any) -> None:
    with pytest.raises(AssemblyError, match=r"^assembly: expected a mapping"):
        Assembly.from_dict(root)


def test_specific_nasties_name_the_field() -> None:
    """Found by the fuzzer (now fixed in assembly.py): each used to escape as another type."""
    cases = {
        "unhashable precedence id (TypeError)": ({"precedence": [[[1], 2]]}, "precedence[0]"),
        "float precedence id (silently 1.0 == 1)": ({"precedence": [[1.0, 2]]}, "precedence[0]"),
        "mixed-type unknown keys (TypeError in sorted)": ({1: 2, "zz": 3}, "unknown top-level"),
        "int beyond float range (OverflowError)": (
            {"measured_sd_default": 10**400}, "measured_sd_default"),
        "100k-character string (unbounded message)": (
            {"measured_sd_default": "x" * 10**5}, "measured_sd_default"),
        "time beyond float32 (inf in the env)": ({"tasks": [
            {"id": 1, "agents": ["cobot"], "cobot_time": 1e300}]}, "cobot_time"),
        "sd that overflows the lognormal": ({"tasks": [
            {"id": 1, "agents": ["operator"], "operator_mean": 1.0, "operator_sd": 1e300}]},
            "operator_sd"),
        "time that vanishes in float32": ({"tasks": [
            {"id": 1, "agents": ["operator"], "operator_mean": 1e-300}]}, "operator_mean"),
        "huge task id (unprintable)": ({"tasks": [
            {"id": 10**5000, "agents": ["cobot"], "cobot_time": 1.0}]}, ".id"),
    }
    for name, (patch, field) in cases.items():
        d = {**copy.deepcopy(BASE), **patch}
        with pytest.raises(AssemblyError) as info:
            Assembly.from_dict(d)
        assert field in str(info.value), (name, str(info.value))
        assert len(str(info.value)) < 2000, name
    # self-referencing and very deep values are reported with a bounded repr, not a RecursionError
    loop: list = []
    loop.append(loop)
    deep: list = []
    for _ in range(100_000):
        deep = [deep]
    for bad in (loop, deep):
        with pytest.raises(AssemblyError, match=r"tasks\[0\]: expected a mapping"):
            Assembly.from_dict({"tasks": [bad]})


# ---- YAML text -----------------------------------------------------------------------------------
FOLDER_TEXT = FOLDER_YAML.read_text()
LAUGHS = "\n".join(["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
                   + [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, 9)])
NASTY_YAML = [
    "", "~", "null", "42", "'tasks'", "- 1\n- 2", "[" * 5000 + "]" * 5000, "{" * 3000,
    "tasks: 2001-13-45", "tasks:\n  - id: 1" + "0" * 5000, "tasks: !!python/object:os.system x",
    "? [1]\n: 2", "tasks: &a [*a]", "tasks: !!binary AAAA", "tasks: !!float abc",
    "tasks: !!int abc", "tasks: !!timestamp 2001", "\t", "tasks: [\n", "name: a\nname: b\n",
    "%YAML 9.9\n---\ntasks: []", "tasks:\n- {id: 1, agents: *nope}",
    LAUGHS + "\ntasks: [*a8]\n", "name: x\ntasks:\n  - {id: 1, agents: [cobot], cobot_time: .inf}",
    FOLDER_TEXT.replace("precedence: []", "precedence: [[1, 3], [3, 1]]"),
    FOLDER_TEXT + "\nextra: 1\n", FOLDER_TEXT.replace("0.372", "-0.372"),
    FOLDER_TEXT.replace("0.372", ".nan"), FOLDER_TEXT.replace("id: 7,", "id: 6,"),
]


@st.composite
def yaml_texts(draw) -> bytes:
    how = draw(st.sampled_from(["nasty", "text", "binary", "cut", "insert", "replace", "dupline"]))
    if how == "nasty":
        return draw(st.sampled_from(NASTY_YAML)).encode()
    if how == "text":
        return draw(st.text(max_size=200)).encode("utf-8", "surrogatepass")
    if how == "binary":
        return draw(st.binary(max_size=300))
    text = FOLDER_TEXT
    i = draw(st.integers(0, len(text)))
    if how == "cut":
        j = draw(st.integers(i, min(len(text), i + 400)))
        text = text[:i] + text[j:]
    elif how == "insert":
        text = text[:i] + draw(st.text(
            alphabet=st.sampled_from(list("[]{}:,-&*!|>'\"#% \n\t0123456789.eE") + ["\x00", "é"]),
            max_size=8)) + text[i:]
    elif how == "replace" and text:
        i = min(i, len(text) - 1)
        text = text[:i] + draw(st.characters()) + text[i + 1:]
    else:
        lines = text.splitlines(keepends=True)
        k = draw(st.integers(0, len(lines) - 1))
        text = "".join(lines[:k + 1] + [lines[k]] + lines[k + 1:])
    return text.encode("utf-8", "surrogatepass")


@FUZZ
@given(raw=yaml_texts(), seed=st.integers(0, 100))
def test_fuzzed_yaml_is_valid_or_fails_naming_the_file_and_field(raw: bytes, seed: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "assembly.yaml"
        path.write_bytes(raw)
        with time_limit(20):
            try:
                asm = Assembly.from_yaml(path)
            except AssemblyError as exc:
                msg = str(exc)
                if msg.startswith("assembly file"):
                    event(msg.split(":")[0].replace(repr(str(path)), "<path>"))
                    assert repr(str(path)) in msg, msg
                    assert len(msg) < 2000
                else:
                    assert_names_field(msg, source=str(path), in_file=True)
                return
            event("valid assembly: env stepped")
            assert_env_runs(asm, "gaussian", seed)


def test_unreadable_assembly_files(tmp_path: Path) -> None:
    with pytest.raises(AssemblyError, match="not found"):
        Assembly.from_yaml(tmp_path / "missing.yaml")
    with pytest.raises(AssemblyError, match="not found"):
        Assembly.from_yaml(tmp_path)  # a directory
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes("name: caf\xe9\n".encode("latin-1"))
    with pytest.raises(AssemblyError, match="unreadable"):
        Assembly.from_yaml(bad)


# ================================================================================================
# 2. bad overrides
# ================================================================================================
# (overrides, where it must fail: "env" = make_env_from_cfg, "train" = TrainSettings.from_cfg,
#  text the message must contain)
BAD_OVERRIDES = [
    ("env.num_envs=abc", "train", "env.num_envs"),
    ("env.num_envs=2.5", "train", "env.num_envs"),
    ("env.num_envs=-3", "train", "env.num_envs"),
    ("env.num_envs=abc", "env", "env.num_envs"),
    ("env.num_envs=true", "env", "env.num_envs"),
    ("env.num_envs=0", "env", "env.num_envs"),
    ("env.num_envs=1000000000000", "env", "num_envs=1000000000000"),
    ("scenario=stress scenario.iterations=100000000000", "env", "scenario.iterations"),
    ("scenario.iterations=0", "env", "scenario.iterations"),
    ("scenario.iterations=abc", "env", "scenario.iterations"),
    ("env.device=tpu", "env", "env.device"),
    ("env.device=cuda:abc", "env", "env.device"),
    ("env.obs_mode=full", "env", "env.obs_mode"),
    ("env.log_schedule=maybe", "env", "env.log_schedule"),
    ("assembly=123", "env", "assembly"),
    ("assembly=/nonexistent/asm.yaml", "env", "assembly file not found"),
    ("assembly=nope", "env", "unknown assembly 'nope'"),
    ("seed=abc", "env", "seed"),
    ("seed=1.5", "env", "seed"),
    ("seed=100000000000000000000000", "env", "seed"),
    ("scenario.operator_model=abc", "env", "operator_model"),
    ("scenario.operator_model.kind=uniform", "env", "operator_model.kind"),
    ("scenario.operator_model.sigma=-0.05", "env", "operator_model.sigma"),
    ("scenario.operator_model.sigma=abc", "env", "operator_model.sigma"),
    ("scenario.operator_model.sigma=nan", "env", "operator_model.sigma"),
    ("scenario.operator_model.sigma=1e300", "env", "operator_model.sigma"),
    ("scenario.operator_model.sigma_mode=percent", "env", "operator_model.sigma_mode"),
    ("scenario.operator_model.truncate_frac=1.5", "env", "operator_model.truncate_frac"),
    ("scenario=bimodal scenario.operator_model.mixture_prob=1.5", "env", "mixture_prob"),
    ("scenario=bimodal scenario.operator_model.mixture_prob=-0.1", "env", "mixture_prob"),
    ("scenario=bimodal scenario.operator_model.mixture_task=99", "env", "mixture_task"),
    ("scenario=bimodal scenario.operator_model.mixture_task=abc", "env", "mixture_task"),
    ("scenario=bimodal scenario.operator_model.mixture_shift=1e300", "env", "mixture_shift"),
    ("scenario=stress scenario.stress=abc", "env", "scenario.stress"),
    ("scenario=stress scenario.stress.eta=1.5", "env", "scenario.stress.eta"),
    ("scenario=stress scenario.stress.rate=-1", "env", "scenario.stress.rate"),
    ("scenario=stress scenario.stress.rate=1e300", "env", "scenario.stress.rate"),
    ("scenario=stress scenario.stress.threshold=2", "env", "scenario.stress.threshold"),
    ("scenario=stress scenario.stress.rest_mode=halve", "env", "scenario.stress.rest_mode"),
    ("scenario=stress scenario.stress.rest_minutes=1e300", "env", "scenario.stress.rest_minutes"),
    ("scenario=stress scenario.stress.max_consecutive_rests=-1", "env", "max_consecutive_rests"),
    ("scenario=stress scenario.stress.max_consecutive_rests=2.5", "env", "max_consecutive_rests"),
    ("scenario=stress scenario.stress.max_consecutive_rests=1000000000000", "env",
     "max_consecutive_rests"),
    ("scenario=stress scenario.stress.enabled=maybe", "env", "scenario.stress.enabled"),
    ("reward.kind=makespan", "env", "reward.kind"),
    ("reward.beta=-1", "env", "reward.beta"),
    ("reward.beta=abc", "env", "reward.beta"),
    ("scenario=stress reward.beta=1e300", "env", "reward.beta"),
    ("reward.threshold=1.5", "env", "reward.threshold"),
    ("optim.lr=abc", "train", "optim.lr"),
    ("optim.lr=-1", "train", "optim.lr"),
    ("optim.lr=nan", "train", "optim.lr"),
    ("optim.max_grad_norm=abc", "train", "optim.max_grad_norm"),
    ("loss.gamma=2", "train", "loss.gamma"),
    ("loss.tau=0", "train", "loss.tau"),
    ("collector.eps_init=1.5", "train", "collector.eps_init"),
    ("collector.eps_end=-0.1", "train", "collector.eps_end"),
    ("collector.eps_anneal_iterations=-1", "train", "collector.eps_anneal_iterations"),
    ("train.episodes=2.5", "train", "train.episodes"),
    ("train.episodes=0", "train", "train.episodes"),
    ("buffer.batch_size=abc", "train", "buffer.batch_size"),
    ("buffer.batch_size=1000 buffer.size=10", "train", "buffer.batch_size"),
    ("collector.frames_per_batch=60", "train", "env.num_envs"),
    ("checkpointing.every_frames=0", "train", "checkpointing.every_frames"),
    ("train.eval_seed=0", "train", "train.eval_seed"),
    ("scenario=nope", "compose", "unknown scenario"),
    ("reward=nope", "compose", "unknown reward"),
]


@pytest.mark.parametrize("overrides,stage,fragment", BAD_OVERRIDES,
                         ids=[f"{s}:{o}" for o, s, _ in BAD_OVERRIDES])
def test_bad_override_is_a_config_error_naming_the_key(overrides: str, stage: str,
                                                       fragment: str) -> None:
    if stage == "compose":
        with pytest.raises(ConfigError) as info:
            compose_config(overrides.split())
    else:
        cfg = compose_config(overrides.split())
        with pytest.raises((ConfigError, AssemblyError)) as info:
            TrainSettings.from_cfg(cfg) if stage == "train" else make_env_from_cfg(cfg)
    msg = str(info.value)
    assert fragment in msg, msg
    assert "\n" not in msg and len(msg) < 600, msg


# training keys that TrainSettings.from_cfg (hrc_torchrl/learn/settings.py) must check itself:
# each of these crashes later with a TypeError/ValueError/AttributeError deep in the loop, or
# after run files have been written, or tries to allocate terabytes
UNVALIDATED_TRAIN_KEYS = [
    "train.eval_seed=abc", "train.num_threads=abc", "train.num_threads=-1",
    "collector.init_random_frames=abc", "logger.log_every_frames=abc",
    "checkpointing.save_buffer=abc", "loss.double_dqn=abc", "env.device=5",
    "buffer.size=1000000000000", "optim.updates_per_frame=1e300",
    "train.eval_episodes=100000000000", "train.final_eval_episodes=100000000000",
    "train.eval_every_frames=abc", "logger.backend=foo", "resume=5",
    "network.num_cells=abc", "network.activation=sigmoid", "loss.loss_function=huber",
]


@pytest.mark.parametrize("override", UNVALIDATED_TRAIN_KEYS)
def test_train_settings_check_every_key(override: str) -> None:
    cfg = compose_config([override])
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=re.escape(key)):
        TrainSettings.from_cfg(cfg)


@pytest.mark.parametrize("override", ["optim.lr=[", "optim.lr=]", "optim.lr=${",
                                      "optim.lr='abc"])
def test_unparsable_override_is_a_config_error_naming_it(override: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(repr(override))):
        compose_config([override])


def test_override_with_extra_equals_is_a_string_value() -> None:
    with pytest.raises(ConfigError, match="optim.lr"):
        TrainSettings.from_cfg(compose_config(["optim.lr=1=2="]))  # Hydra reads the string '1=2='


@pytest.mark.parametrize("override,exc_name,fragment", [
    ("foo.bar=1", "ConfigCompositionException", "foo.bar"),
    ("optim=nope", "MissingConfigException", "optim/nope"),
])
def test_syntactically_bad_overrides_fail_in_hydra(override: str, exc_name: str,
                                                   fragment: str) -> None:
    """Acceptable: Hydra's own exception, raised before any config exists, naming the key."""
    from hydra.errors import HydraException

    with pytest.raises(HydraException) as info:
        compose_config([override])
    assert type(info.value).__name__ == exc_name
    assert fragment in str(info.value)


def _run_cli(module: str, tmp: Path, *overrides: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
           "HYDRA_FULL_ERROR": "0"}
    return subprocess.run(
        [sys.executable, "-m", module, *overrides, f"hydra.run.dir={tmp}", "logger=none"],
        capture_output=True, text=True, timeout=120, cwd=tmp.parent, env=env)


# (optim.lr=-1 through the CLI: tests/test_train.py::test_cli_refuses_typos_...)
CLI_CASES = [("scenario.operator_model.sigma=-1", "operator_model.sigma"),
             ("scenario=stress scenario.stress.eta=2", "scenario.stress.eta")]


@pytest.fixture(scope="module")
def cli_results(tmp_path_factory) -> list[tuple[str, str, subprocess.CompletedProcess, Path]]:
    """Each of ``CLI_CASES`` through ``python -m hrc_torchrl.train`` in one interpreter
    (tests/cli_batch.py), and the first of them again in a process of its own."""
    from cli_batch import run_cli_batch

    root = tmp_path_factory.mktemp("cli")
    runs = [root / f"run{k}" for k in range(len(CLI_CASES))]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "WANDB_MODE": "disabled",
           "HYDRA_FULL_ERROR": "0"}
    procs = run_cli_batch("hrc_torchrl.train",
                          [[*o.split(), f"hydra.run.dir={r}", "logger=none"]
                           for (o, _), r in zip(CLI_CASES, runs, strict=True)],
                          cwd=root, env=env, timeout=240)
    out = [(o, key, p, r) for (o, key), p, r in zip(CLI_CASES, procs, runs, strict=True)]
    own = root / "own" / "run"
    own.parent.mkdir()
    first, key = CLI_CASES[0]
    return [*out, (first, key, _run_cli("hrc_torchrl.train", own, *first.split()), own)]


def test_cli_batch_gives_what_a_real_process_gives(cli_results) -> None:
    """tests/cli_batch.py's run of a command line is the real process's: exit status, stdout,
    stderr."""
    batched, real = cli_results[0], cli_results[-1]
    assert batched[0] == real[0]
    assert (batched[2].returncode, batched[2].stdout, batched[2].stderr) == \
        (real[2].returncode, real[2].stdout, real[2].stderr)


def test_cli_bad_override_exits_nonzero_naming_the_key_and_writes_nothing(cli_results) -> None:
    for overrides, key, proc, run in cli_results:
        assert proc.returncode != 0, (overrides, proc.stdout[-2000:], proc.stderr[-2000:])
        assert key in proc.stdout + proc.stderr, (overrides, proc.stderr[-2000:])
        # not even Hydra's stub (.hydra/, an empty log) is left behind
        assert not run.exists(), (overrides, sorted(p.name for p in run.iterdir()))


def test_cli_bad_override_prints_one_clear_line_without_traceback(cli_results) -> None:
    for overrides, key, proc, _ in cli_results:
        out = proc.stdout + proc.stderr
        assert "Traceback" not in out, (overrides, out[-2000:])
        lines = [ln for ln in out.splitlines() if key in ln]
        assert len(lines) == 1 and lines[0].startswith("error: "), (overrides, out[-2000:])


# ================================================================================================
# 3. bad actions
# ================================================================================================
def _stress_env_mid_episode(num_envs: int = 4):
    env = make_env("stress", num_envs=num_envs, seed=3, log_schedule=True)
    td = env.reset()
    for _ in range(7):
        td = env.step(env.rand_action(td))["next"]
    return env, td


def _forbidden(td) -> torch.Tensor:
    """A valid action everywhere except env 1, which gets its first forbidden action."""
    mask = td["action_mask"]
    action = mask.int().argmax(-1)
    action[1] = int((~mask[1]).nonzero()[0, 0])
    return action


BAD_ACTIONS = {
    "mask-forbidden in one env": (_forbidden, ValueError, r"env indices \[1\]"),
    "rest mid-iteration": (lambda td: torch.zeros(4, dtype=torch.long), ValueError, "action mask"),
    "negative": (lambda td: torch.full((4,), -1), ValueError, "action mask"),
    "one past the last": (lambda td: torch.full((4,), 21), ValueError, "action mask"),
    "2**40": (lambda td: torch.full((4,), 2**40), ValueError, "action mask"),
    "float": (lambda td: td["action_mask"].float().argmax(-1).float(), TypeError, "integer"),
    "float64 integral": (lambda td: torch.full((4,), 11.0, dtype=torch.float64), TypeError,
                         "integer"),
    "bool": (lambda td: torch.ones(4, dtype=torch.bool), TypeError, "integer"),
    "complex": (lambda td: torch.ones(4, dtype=torch.complex64), TypeError, "integer"),
    "shape [N, 2]": (lambda td: torch.ones(4, 2, dtype=torch.long), ValueError, "shape"),
    "shape [1, N]": (lambda td: torch.ones(1, 4, dtype=torch.long), ValueError, "shape"),
    "shape [N+1]": (lambda td: torch.ones(5, dtype=torch.long), ValueError, "shape"),
    "scalar": (lambda td: torch.tensor(11), ValueError, "shape"),
    "meta device": (lambda td: torch.ones(4, dtype=torch.long, device="meta"), ValueError,
                    "meta"),
}


@pytest.mark.parametrize("name", list(BAD_ACTIONS))
def test_bad_action_raises_clearly_and_changes_nothing(name: str) -> None:
    make_action, exc, match = BAD_ACTIONS[name]
    env, td = _stress_env_mid_episode()
    action = make_action(td)
    before = snapshot(env)
    with pytest.raises(exc, match=match):
        if action.device.type == "meta":  # a cpu TensorDict cannot hold it: a device-less one can
            env.step(TensorDict({**dict(td.items()), "action": action}, batch_size=[4]))
        elif action.shape[:1] == (4,):
            td.set("action", action)
            env.step(td)
        else:  # a TensorDict of batch [4] refuses it already; the env's own check is the same
            env._check_action(action)
    assert_same_state(before, snapshot(env))
    # the env is not wedged: a valid action goes through
    td = td.exclude("action")
    td.set("action", td["action_mask"].int().argmax(-1))
    env.step(td)


def test_non_tensor_actions_are_type_errors() -> None:
    import numpy as np

    env, td = _stress_env_mid_episode()
    before = snapshot(env)
    valid = td["action_mask"].int().argmax(-1)
    for bad in (valid.tolist(), np.asarray(valid), tuple(valid.tolist()), None, "1,2,3,4",
                TensorDict({}, [4])):
        with pytest.raises((TypeError, ValueError)):
            env._check_action(bad)
    assert_same_state(before, snapshot(env))
    # through a TensorDict a python list becomes a tensor and is validated as usual
    td["action"] = valid.tolist()
    env.step(td)


@pytest.mark.parametrize("dtype", [torch.int8, torch.int16, torch.int32, torch.uint8])
def test_small_integer_dtypes_step_like_int64(dtype: torch.dtype) -> None:
    a, td_a = _stress_env_mid_episode()
    b, td_b = _stress_env_mid_episode()
    action = td_a["action_mask"].int().argmax(-1)
    td_a.set("action", action)
    td_b.set("action", action.to(dtype))
    out_a, out_b = a.step(td_a)["next"], b.step(td_b)["next"]
    assert_same_state(snapshot(a), snapshot(b))
    torch.testing.assert_close(out_a["observation"], out_b["observation"])


def test_terminated_envs_in_a_staggered_batch_take_only_the_noop() -> None:
    env = make_env("stress", num_envs=6, seed=4, reward="elapsed")
    td = env.reset()
    for _ in range(5000):  # until some, but not all, episodes have ended
        done = td["done"].squeeze(-1)
        if done.any() and not done.all():
            break
        td = env.step(env.rand_action(td))["next"]
    done = td["done"].squeeze(-1)
    assert done.any() and not done.all()
    d = int(done.nonzero()[0, 0])
    before = snapshot(env)
    for stale in (1, 11, 20):
        action = td["action_mask"].int().argmax(-1)
        action[d] = stale
        td.set("action", action)
        with pytest.raises(ValueError, match=rf"env indices \[{d}.*terminated"):
            env.step(td)
        assert_same_state(before, snapshot(env))
    td.set("action", td["action_mask"].int().argmax(-1))  # 0 on the terminated ones
    nxt = env.step(td)["next"]
    assert float(nxt["reward"][d, 0]) == 0.0
    assert bool(nxt["done"][d, 0])


# ================================================================================================
# 4. bad checkpoints
# ================================================================================================
@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Two finished tiny runs: default (paper obs) and obs_mode=extended."""
    base = tmp_path_factory.mktemp("runs")
    out = {}
    for name, extra in (("paper", []), ("extended", ["env.obs_mode=extended"])):
        train(compose_config(TINY + extra), base / name)
        out[name] = base / name
    return out


def files_of(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


@pytest.fixture
def paper_run(runs, tmp_path) -> Path:
    run = tmp_path / "paper"
    shutil.copytree(runs["paper"], run)
    return run


@pytest.mark.parametrize("keep", [0.0, 0.01, 0.5, 0.999])
def test_truncated_checkpoint_is_refused_and_nothing_is_written(paper_run: Path, tmp_path: Path,
                                                                keep: float) -> None:
    last = paper_run / "checkpoints" / "last.pt"
    data = last.read_bytes()
    last.write_bytes(data[:int(len(data) * keep)])
    before = files_of(paper_run)
    with pytest.raises(CheckpointError, match="unreadable"):
        train(compose_config(TINY + ["train.episodes=32", f"resume={paper_run}"]),
              tmp_path / "elsewhere")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_policy(last)
    with pytest.raises(CheckpointError, match="unreadable"):
        read_checkpoint(last)
    assert files_of(paper_run) == before, "a refused resume changed the run's files"
    assert not (tmp_path / "elsewhere").exists()


def test_evaluate_cli_refuses_a_truncated_checkpoint(paper_run: Path, tmp_path: Path) -> None:
    final = paper_run / "checkpoints" / "final.pt"
    final.write_bytes(final.read_bytes()[: final.stat().st_size // 2])
    before = files_of(paper_run)
    proc = _run_cli("hrc_torchrl.evaluate", tmp_path / "eval", "episodes=4",
                    f"checkpoint={final}", "schedulers=[static,rl]")
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "unreadable" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert files_of(paper_run) == before
    assert not (tmp_path / "eval" / "results.json").exists()


def _refused_resume(run: Path, tmp_path: Path, exc: type, match: str, *extra: str) -> None:
    before = files_of(run)
    with pytest.raises(exc, match=match):
        train(compose_config(TINY + ["train.episodes=32", f"resume={run}", *extra]),
              tmp_path / "elsewhere")
    assert files_of(run) == before, "a refused resume changed the run's files"
    assert not (tmp_path / "elsewhere").exists()


def test_extended_checkpoint_resumed_or_loaded_for_paper_obs(runs, tmp_path: Path) -> None:
    run = tmp_path / "ext"
    shutil.copytree(runs["extended"], run)
    _refused_resume(run, tmp_path, ConfigError, "env.obs_mode")
    ckpt = read_checkpoint(run)
    paper_env = make_env("high_variance", num_envs=1)
    with pytest.raises(CheckpointError, match="observation size 75"):
        check_compatible(ckpt, paper_env.obs_dim, paper_env.A)


def test_forged_header_that_does_not_match_the_weights(runs, tmp_path: Path) -> None:
    """An extended-obs checkpoint whose header and config claim paper obs."""
    run = tmp_path / "forged"
    shutil.copytree(runs["extended"], run)
    for path in sorted((run / "checkpoints").glob("*.pt")):  # last, final and best
        ckpt = torch.load(path, weights_only=False)
        ckpt["obs_dim"], ckpt["obs_mode"] = 70, "paper"
        ckpt["config"]["env"]["obs_mode"] = "paper"
        torch.save(ckpt, path)
    _refused_resume(run, tmp_path, CheckpointError, "weight shapes")
    with pytest.raises(CheckpointError, match="weight shapes"):
        load_policy(run)


@pytest.mark.parametrize("extra,key", [
    (["scenario=stress"], "scenario.name"),
    (["scenario=bimodal"], "scenario.name"),
    (["reward=task_duration"], "reward.kind"),
    (["network.num_cells=[64,64]"], "network.num_cells"),
    (["network.activation=tanh"], "network.activation"),
    (["assembly=<modified folder>"], "assembly"),
])
def test_checkpoint_of_another_problem_or_network_is_refused(paper_run: Path, tmp_path: Path,
                                                             extra: list[str], key: str) -> None:
    if extra == ["assembly=<modified folder>"]:  # same name, other content: refused by content
        modified = tmp_path / "folder.yaml"
        modified.write_text(FOLDER_YAML.read_text().replace("operator_mean: 0.505",
                                                            "operator_mean: 0.9"))
        extra = [f"assembly={modified}"]
    _refused_resume(paper_run, tmp_path, ConfigError, re.escape(key), *extra)


class _Evil:
    """Unpickling this runs os.makedirs(marker): what a hostile .pt file can do."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def test_checkpoint_that_would_run_code_is_refused_unexecuted(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    torch.save({"format": "hrc_torchrl/ddqn-v1", "payload": _Evil(marker)}, evil)
    with pytest.raises(CheckpointError, match="unreadable"):
        read_checkpoint(evil)
    with pytest.raises(CheckpointError):
        load_policy(evil)
    assert not marker.exists(), "unpickling the checkpoint ran code"


@pytest.mark.parametrize("content,match", [
    ([1, 2, 3], "not a hrc_torchrl/ddqn-v1"),
    ({"format": "other"}, "not a hrc_torchrl/ddqn-v1"),
    ({"format": "hrc_torchrl/ddqn-v1"}, "lacks"),
    ("text", "not a hrc_torchrl/ddqn-v1"),
])
def test_foreign_torch_files_are_refused(tmp_path: Path, content: Any, match: str) -> None:
    path = tmp_path / "x.pt"
    torch.save(content, path)
    with pytest.raises(CheckpointError, match=match):
        read_checkpoint(path)


def test_checkpoint_with_wrongly_typed_blocks_is_refused(paper_run: Path, tmp_path: Path) -> None:
    good = torch.load(paper_run / "checkpoints" / "last.pt", weights_only=False)
    for key, value, match in (("obs_dim", "70", "obs_dim"), ("actor", [1], "actor"),
                              ("counters", {"frames": -1}, "counters.frames"),
                              ("loss", {"w": 1.0}, "loss entries")):
        path = tmp_path / f"{key}.pt"
        torch.save({**good, key: value}, path)
        with pytest.raises(CheckpointError, match=match):
            read_checkpoint(path)


def test_not_a_checkpoint_at_all(tmp_path: Path) -> None:
    (tmp_path / "empty_run").mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        read_checkpoint(tmp_path / "empty_run")
    junk = tmp_path / "junk.pt"
    # a plain pickle (not a torch zip file), in the protocol torch.load expects, so that torch
    # does not warn about the protocol before refusing it
    junk.write_bytes(pickle.dumps({"format": "hrc_torchrl/ddqn-v1"}, protocol=2))
    with pytest.raises(CheckpointError):
        read_checkpoint(junk)
