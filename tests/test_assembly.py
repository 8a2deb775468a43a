"""The problem definition (docs/model.md §1, §7) and config validation: what loads, and what is refused."""

from __future__ import annotations

import copy
import math
from typing import Any

import pytest

from hrc_torchrl.config import make_env
from hrc_torchrl.errors import AssemblyError, ConfigError
from hrc_torchrl.problem.assembly import Assembly, load_assembly
from hrc_torchrl.problem.operator_models import (
    BimodalTimeModel,
    GaussianTimeModel,
    LognormalTimeModel,
    make_operator_model,
)
from hrc_torchrl.sim import RewardConfig, StressConfig

# ---- docs/model.md §1 tables ---------------------------------------------------------------------------
OPERATOR_ONLY = {1, 2, 3, 4, 5, 6, 10}
COBOT_ONLY = {11, 15, 16, 17, 18, 19, 20}
COMMON = {7, 8, 9, 12, 13, 14}
COBOT_TIME = {7: 0.372, 8: 1.100, 9: 0.685, 11: 0.470, 12: 0.489, 13: 0.271, 14: 1.100,
              15: 0.620, 16: 0.333, 17: 0.230, 18: 0.878, 19: 0.809, 20: 0.711}
OP_MEAN = {1: 0.505, 2: 0.688, 3: 0.343, 4: 1.029, 5: 0.517, 6: 0.519, 7: 0.338, 8: 0.997,
           9: 0.670, 10: 0.510, 12: 0.600, 13: 0.294, 14: 0.980}
OP_SD = {1: 0.082, 2: 0.126, 3: 0.056, 4: 0.185, 5: 0.097, 6: 0.090, 7: 0.058, 8: 0.179,
         9: 0.099, 10: 0.078, 12: None, 13: 0.055, 14: 0.178}


def test_default_folder_loads(folder_assembly: Assembly) -> None:
    asm = folder_assembly
    assert asm.num_tasks == 20
    assert asm.task_ids == tuple(range(1, 21))
    assert asm.precedence == ()
    ids = asm.task_ids
    assert {ids[i] for i in asm.cobot_tasks} == COBOT_ONLY | COMMON
    assert {ids[i] for i in asm.operator_tasks} == OPERATOR_ONLY | COMMON
    assert {ids[i] for i in asm.common_tasks} == COMMON
    for t in asm.tasks:
        assert t.cobot_time == COBOT_TIME.get(t.id)
        assert t.operator_mean == OP_MEAN.get(t.id)
        assert t.operator_sd == OP_SD.get(t.id)
        assert t.cobot_ok == (t.id in COBOT_TIME)
        assert t.operator_ok == (t.id in OP_MEAN)
    # per-index views, NaN where the agent cannot do the task; task 12 -> measured_sd_default
    assert asm.measured_sd_default == 0.1
    for i, t in enumerate(asm.tasks):
        for got, ref in ((asm.cobot_times()[i], COBOT_TIME.get(t.id)),
                         (asm.operator_means()[i], OP_MEAN.get(t.id))):
            assert (math.isnan(got) and ref is None) or got == ref
        sd = asm.operator_sds()[i]
        if t.id in OP_SD:
            assert sd == (0.1 if OP_SD[t.id] is None else OP_SD[t.id])
        else:
            assert math.isnan(sd)
    assert asm.index_of(14) == 13
    with pytest.raises(AssemblyError, match="unknown task id 21"):
        asm.index_of(21)


def test_load_assembly_by_name_and_path(folder_assembly: Assembly, tmp_path) -> None:
    from hrc_torchrl.problem.assembly import default_conf_dir

    by_path = load_assembly(default_conf_dir() / "assemblies" / "folder.yaml")
    assert by_path == folder_assembly
    with pytest.raises(AssemblyError, match="nope"):
        load_assembly("nope")
    with pytest.raises(AssemblyError, match="not found"):
        load_assembly(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("tasks: [ {id: 1, agents: [cobot]")
    with pytest.raises(AssemblyError, match="not valid YAML"):
        load_assembly(bad)


def _base() -> dict[str, Any]:
    return {
        "name": "tiny",
        "tasks": [
            {"id": 1, "agents": ["operator"], "operator_mean": 0.5, "operator_sd": 0.1},
            {"id": 2, "agents": ["cobot"], "cobot_time": 0.25},
            {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 0.75,
             "operator_mean": 1.0},
        ],
        "precedence": [[1, 3]],
    }


def test_small_assembly_with_precedence_loads() -> None:
    data = _base()
    data["tasks"] = list(reversed(data["tasks"]))  # tasks are sorted by id
    asm = Assembly.from_dict(data)
    assert asm.task_ids == (1, 2, 3)
    assert asm.precedence == ((0, 2),)
    assert asm.cobot_tasks == (1, 2) and asm.operator_tasks == (0, 2) and asm.common_tasks == (2,)
    assert asm.operator_sds() == [0.1, pytest.approx(math.nan, nan_ok=True), 0.1]


def _with_task(k: int, **changes: Any) -> dict[str, Any]:
    data = _base()
    task = data["tasks"][k]
    for key, v in changes.items():
        if v is _DROP:
            task.pop(key, None)
        else:
            task[key] = v
    return data


_DROP = object()

# (description, data, fragments that the message must contain)
INVALID_ASSEMBLIES = [
    ("no agent", _with_task(0, agents=[]), ["agents", "task 1", "no agent"]),
    ("unknown agent", _with_task(0, agents=["human"]), ["agents", "'human'"]),
    ("agents not a list", _with_task(0, agents="operator"), ["agents", "'operator'"]),
    ("cobot without cobot_time", _with_task(2, cobot_time=_DROP), ["cobot_time", "task 3"]),
    ("operator without mean", _with_task(2, operator_mean=_DROP), ["operator_mean", "task 3"]),
    ("zero cobot time", _with_task(1, cobot_time=0), ["id=2", "cobot_time", "0"]),
    ("negative cobot time", _with_task(1, cobot_time=-0.5), ["cobot_time", "-0.5"]),
    ("zero operator mean", _with_task(0, operator_mean=0.0), ["operator_mean", "0.0"]),
    ("negative operator mean", _with_task(0, operator_mean=-1), ["operator_mean", "-1"]),
    ("negative sd", _with_task(0, operator_sd=-0.1), ["operator_sd", "-0.1"]),
    ("nan cobot time", _with_task(1, cobot_time=math.nan), ["cobot_time", "nan"]),
    ("inf cobot time", _with_task(1, cobot_time=math.inf), ["cobot_time", "inf"]),
    ("nan operator mean", _with_task(0, operator_mean=math.nan), ["operator_mean", "nan"]),
    ("inf operator mean", _with_task(2, operator_mean=-math.inf), ["operator_mean", "-inf"]),
    ("nan sd", _with_task(0, operator_sd=math.nan), ["operator_sd", "nan"]),
    ("string time", _with_task(1, cobot_time="fast"), ["cobot_time", "'fast'"]),
    ("bool time", _with_task(1, cobot_time=True), ["cobot_time", "True"]),
    ("cobot time for operator-only task", _with_task(0, cobot_time=0.3),
     ["cobot_time", "0.3", "task 1"]),
    ("operator mean for cobot-only task", _with_task(1, operator_mean=0.3),
     ["operator_mean", "task 2"]),
    ("string id", _with_task(0, id="a"), ["id", "'a'"]),
    ("zero id", _with_task(0, id=0), ["id", "0"]),
    ("bool id", _with_task(0, id=True), ["id", "True"]),
    ("float id", _with_task(0, id=1.0), ["id", "1.0"]),
    ("duplicate id", _with_task(1, id=1), ["id", "duplicate", "1"]),
    ("bad operator_n", _with_task(0, operator_n=-3), ["operator_n", "-3"]),
    ("unknown task key", _with_task(0, colour="red"), ["colour"]),
    ("task not a mapping", {"tasks": [5]}, ["tasks[0]", "5"]),
    ("empty task list", {"tasks": []}, ["tasks", "empty"]),
    ("no task list", {"name": "x"}, ["tasks", "None"]),
    ("tasks not a list", {"tasks": "abc"}, ["tasks", "'abc'"]),
    ("not a mapping", [1, 2], ["mapping", "list"]),
    ("unknown top-level key", {**_base(), "taks": []}, ["taks"]),
    ("name not a string", {**_base(), "name": 3}, ["name", "3"]),
    ("negative measured_sd_default", {**_base(), "measured_sd_default": -1},
     ["measured_sd_default", "-1"]),
    ("unknown id in precedence", {**_base(), "precedence": [[1, 99]]},
     ["precedence[0]", "unknown task id 99"]),
    ("bool id in precedence", {**_base(), "precedence": [[True, 3]]},
     ["precedence[0]", "True"]),
    ("precedence pair of 3", {**_base(), "precedence": [[1, 2, 3]]},
     ["precedence[0]", "[1, 2, 3]"]),
    ("precedence not a list", {**_base(), "precedence": "1<3"}, ["precedence", "'1<3'"]),
    ("self precedence", {**_base(), "precedence": [[2, 2]]}, ["precedence[0]", "2"]),
    ("precedence 2-cycle", {**_base(), "precedence": [[1, 3], [3, 1]]},
     ["precedence", "cycle", "1", "3"]),
    ("precedence 3-cycle", {**_base(), "precedence": [[1, 2], [2, 3], [3, 1]]},
     ["precedence", "cycle", "1 -> 2 -> 3 -> 1"]),
]


@pytest.mark.parametrize("data,fragments", [c[1:] for c in INVALID_ASSEMBLIES],
                         ids=[c[0] for c in INVALID_ASSEMBLIES])
def test_invalid_assembly_raises_naming_field_and_value(data: Any, fragments: list[str]) -> None:
    with pytest.raises(AssemblyError) as info:
        Assembly.from_dict(copy.deepcopy(data))
    msg = str(info.value)
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"


def test_assembly_error_is_a_value_error() -> None:
    assert issubclass(AssemblyError, ValueError) and issubclass(ConfigError, ValueError)


def test_operator_sd_on_cobot_only_task_names_operator_sd() -> None:
    with pytest.raises(AssemblyError) as info:
        Assembly.from_dict(_with_task(1, operator_sd=0.07))
    msg = str(info.value)
    assert "operator_sd" in msg and "0.07" in msg, msg


# ---- config validation ------------------------------------------------------------------------
INVALID_STRESS = [
    ({"rate": 0}, "scenario.stress.rate", "0"),
    ({"rate": -0.02}, "scenario.stress.rate", "-0.02"),
    ({"rate": math.nan}, "scenario.stress.rate", "nan"),
    ({"rate": "fast"}, "scenario.stress.rate", "'fast'"),
    ({"eta": 0}, "scenario.stress.eta", "0"),
    ({"eta": -0.1}, "scenario.stress.eta", "-0.1"),
    ({"eta": 1.5}, "scenario.stress.eta", "1.5"),
    ({"rest_minutes": 0}, "scenario.stress.rest_minutes", "0"),
    ({"rest_minutes": -1.0}, "scenario.stress.rest_minutes", "-1.0"),
    ({"threshold": 1.2}, "scenario.stress.threshold", "1.2"),
    ({"threshold": -0.1}, "scenario.stress.threshold", "-0.1"),
    ({"source": "cobot"}, "scenario.stress.source", "'cobot'"),
    ({"rest_mode": "halve"}, "scenario.stress.rest_mode", "'halve'"),
    ({"enabled": "yes"}, "scenario.stress.enabled", "'yes'"),
    ({"allow_rest": 1}, "scenario.stress.allow_rest", "1"),
    ({"max_consecutive_rests": -1}, "scenario.stress.max_consecutive_rests", "-1"),
    ({"max_consecutive_rests": 2.5}, "scenario.stress.max_consecutive_rests", "2.5"),
    ({"lambda": 0.1}, "scenario.stress", "lambda"),
]


@pytest.mark.parametrize("cfg,key,value", INVALID_STRESS)
def test_stress_config_invalid(cfg: dict, key: str, value: str) -> None:
    with pytest.raises(ConfigError) as info:
        StressConfig.from_cfg(cfg)
    msg = str(info.value)
    assert key in msg and value in msg, msg


def test_stress_config_valid() -> None:
    assert StressConfig.from_cfg(None) == StressConfig()
    cfg = StressConfig.from_cfg({"enabled": True, "rate": 0.5, "source": "both",
                                 "rest_mode": "subtract", "eta": 1.0, "rest_minutes": 2,
                                 "threshold": 0.0, "max_consecutive_rests": 0})
    assert (cfg.enabled, cfg.rate, cfg.source, cfg.rest_mode, cfg.eta, cfg.rest_minutes,
            cfg.threshold) == (True, 0.5, "both", "subtract", 1.0, 2.0, 0.0)
    assert not cfg.rest_enabled  # max_consecutive_rests == 0
    assert StressConfig.from_cfg({"enabled": True}).rest_enabled
    assert not StressConfig.from_cfg({"enabled": False}).rest_enabled
    assert not StressConfig.from_cfg({"enabled": True, "allow_rest": False}).rest_enabled


INVALID_REWARD = [
    ({"kind": "makespan"}, "reward.kind", "'makespan'"),
    ({"kind": "stress", "base": "stress"}, "reward.base", "'stress'"),
    ({"beta": -1.0}, "reward.beta", "-1.0"),
    ({"beta": math.inf}, "reward.beta", "inf"),
    ({"threshold": 1.5}, "reward.threshold", "1.5"),
    ({"threshold": -0.5}, "reward.threshold", "-0.5"),
    ({"gamma": 0.9}, "reward", "gamma"),
]


@pytest.mark.parametrize("cfg,key,value", INVALID_REWARD)
def test_reward_config_invalid(cfg: dict, key: str, value: str) -> None:
    with pytest.raises(ConfigError) as info:
        RewardConfig.from_cfg(cfg)
    msg = str(info.value)
    assert key in msg and value in msg, msg


def test_reward_config_valid() -> None:
    assert RewardConfig.from_cfg({}) == RewardConfig()
    cfg = RewardConfig.from_cfg({"kind": "stress", "base": "task_duration", "beta": 0,
                                 "threshold": 1})
    assert (cfg.kind, cfg.base, cfg.beta, cfg.threshold) == ("stress", "task_duration", 0.0, 1.0)


_GAUSS = {"kind": "gaussian", "sigma": 0.05, "sigma_mode": "absolute", "truncate_frac": 0.1}
_BIMODAL = {"kind": "bimodal", "sigma": 0.05, "mixture_task": 14, "mixture_prob": 0.1,
            "mixture_shift": 1.0, "mixture_sigma": 0.05}

INVALID_MODELS = [
    ({"kind": "uniform"}, "scenario.operator_model.kind", "'uniform'"),
    ({}, "scenario.operator_model.kind", "None"),
    ({**_GAUSS, "sigma": -0.05}, "scenario.operator_model.sigma", "-0.05"),
    ({**_GAUSS, "sigma": None}, "scenario.operator_model.sigma", "None"),
    ({**_GAUSS, "sigma": math.nan}, "scenario.operator_model.sigma", "nan"),
    ({**_GAUSS, "sigma_mode": "percent"}, "scenario.operator_model.sigma_mode", "'percent'"),
    ({**_GAUSS, "truncate_frac": 1.5}, "scenario.operator_model.truncate_frac", "1.5"),
    ({**_GAUSS, "truncate_frac": -0.1}, "scenario.operator_model.truncate_frac", "-0.1"),
    ({**_BIMODAL, "mixture_prob": 1.5}, "scenario.operator_model.mixture_prob", "1.5"),
    ({**_BIMODAL, "mixture_prob": -0.1}, "scenario.operator_model.mixture_prob", "-0.1"),
    ({**_BIMODAL, "mixture_prob": None}, "scenario.operator_model.mixture_prob", "None"),
    ({**_BIMODAL, "mixture_shift": -1.0}, "scenario.operator_model.mixture_shift", "-1.0"),
    ({**_BIMODAL, "mixture_sigma": -0.05}, "scenario.operator_model.mixture_sigma", "-0.05"),
    ({**_BIMODAL, "mixture_task": 99}, "scenario.operator_model.mixture_task", "99"),
    ({**_BIMODAL, "mixture_task": "14"}, "scenario.operator_model.mixture_task", "'14'"),
    ({**_BIMODAL, "mixture_task": 11}, "scenario.operator_model.mixture_task", "11"),  # cobot-only task
]


@pytest.mark.parametrize("cfg,key,value", INVALID_MODELS)
def test_operator_model_config_invalid(folder_assembly: Assembly, cfg: dict, key: str,
                                       value: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_operator_model(folder_assembly, cfg)
    msg = str(info.value)
    assert key in msg and value in msg, msg


def test_operator_model_config_valid(folder_assembly: Assembly) -> None:
    assert isinstance(make_operator_model(folder_assembly, _GAUSS), GaussianTimeModel)
    assert isinstance(make_operator_model(folder_assembly, _BIMODAL), BimodalTimeModel)
    assert isinstance(make_operator_model(folder_assembly, {"kind": "lognormal"}),
                      LognormalTimeModel)
    rel = make_operator_model(folder_assembly, {**_GAUSS, "sigma_mode": "relative"})
    assert rel.sigma_mode == "relative"


def test_make_env_unknown_names_raise() -> None:
    with pytest.raises(ConfigError, match="nope"):
        make_env(scenario="nope")
    with pytest.raises(ConfigError, match="'nope'"):
        make_env(scenario="low_variance", reward="nope")


@pytest.mark.parametrize("override,key,value", [
    ("scenario.stress.eta=2.0", "scenario.stress.eta", "2.0"),
    ("scenario.stress.rate=0", "scenario.stress.rate", "0"),
    ("scenario.operator_model.sigma=-1", "operator_model.sigma", "-1"),
    ("reward.beta=-3", "reward.beta", "-3"),
])
def test_make_env_invalid_override_raises(override: str, key: str, value: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_env(scenario="stress", overrides=[override])
    msg = str(info.value)
    assert key in msg and value in msg, msg


@pytest.mark.parametrize("kw,key", [({"num_envs": 0}, "num_envs"), ({"iterations": 0}, "iterations"),
                                    ({"obs_mode": "full"}, "obs_mode")])
def test_env_constructor_validation(folder_assembly: Assembly, kw: dict, key: str) -> None:
    from hrc_torchrl.problem.problem import Problem
    from hrc_torchrl.sim import HRCSchedulingEnv

    env_kw = {k: v for k, v in kw.items() if k == "num_envs"}
    problem_kw = {k: v for k, v in kw.items() if k != "num_envs"}
    with pytest.raises(ConfigError, match=key):
        HRCSchedulingEnv(Problem(folder_assembly, GaussianTimeModel(folder_assembly, 0.0),
                                 **problem_kw), **env_kw)


# ---- the shipped configs are the model's defaults (docs/model.md) ---------------------------------------------------
def test_scenario_configs_match_spec() -> None:
    from hrc_torchrl.config import SCENARIOS

    assert set(SCENARIOS) == {"low_variance", "high_variance", "bimodal", "stress", "measured"}
    envs = {s: make_env(s, num_envs=1) for s in SCENARIOS}
    for name, sigma in (("low_variance", 0.05), ("high_variance", 0.2), ("stress", 0.05)):
        m = envs[name].operator_model
        assert type(m) is GaussianTimeModel
        assert (m.sigma, m.sigma_mode, m.truncate_frac) == (sigma, "absolute", 0.1)
    b = envs["bimodal"].operator_model
    assert isinstance(b, BimodalTimeModel)
    assert (b.sigma, b.mixture_prob, b.mixture_shift, b.mixture_sigma) == (0.05, 0.1, 1.0, 0.05)
    assert b.assembly.tasks[b.op_idx[b.mixture_pos]].id == 14
    assert isinstance(envs["measured"].operator_model, LognormalTimeModel)
    for name, env in envs.items():
        assert env.iterations == (15 if name == "stress" else 1)
        assert env.stress_cfg.enabled == (name == "stress")
        assert env.reward_cfg.kind == ("stress" if name == "stress" else "elapsed")
        assert env.assembly.num_tasks == 20
    assert envs["stress"].stress_cfg == StressConfig(
        enabled=True, rate=0.02, source="operator", rest_mode="scale", eta=0.1,
        rest_minutes=1.0, threshold=0.6, max_consecutive_rests=10, allow_rest=True)
    assert envs["stress"].reward_cfg == RewardConfig(kind="stress", base="elapsed", beta=100.0,
                                                     threshold=0.6)


def test_reward_threshold_follows_the_stress_threshold() -> None:
    env = make_env("stress", overrides=["scenario.stress.threshold=0.3"])
    assert env.stress_cfg.threshold == 0.3 and env.reward_cfg.threshold == 0.3
    env = make_env("stress", reward="task_duration",
                   overrides=["scenario.stress.rest_mode=subtract", "scenario.stress.source=both"])
    assert env.reward_cfg.kind == "task_duration"
    assert (env.stress_cfg.rest_mode, env.stress_cfg.source) == ("subtract", "both")
    assert make_env("low_variance", reward="stress").reward_cfg.threshold == 0.6


def test_file_errors_keep_the_file_name_apart_from_the_key(tmp_path) -> None:
    """``<file>: tasks[id=1].cobot_time: ...``, not ``<file>.tasks[...]`` (the key of a config)."""
    path = tmp_path / "bad_prec.yaml"
    path.write_text("tasks:\n  - {id: 1, agents: [cobot], cobot_time: 0.5}\n"
                    "precedence: [[1, 9]]\n")
    with pytest.raises(AssemblyError) as info:
        Assembly.from_yaml(path)
    assert str(info.value).startswith(f"{path}: precedence[0]"), str(info.value)
    with pytest.raises(AssemblyError) as info:
        Assembly.from_dict({"tasks": [{"id": 1, "agents": ["cobot"], "cobot_time": -1}]})
    assert str(info.value).startswith("assembly.tasks[id=1].cobot_time: "), str(info.value)
