"""Policy export (``python -m hrc_torchrl.export``): the exported ONNX / TorchScript model decides
exactly as the checkpoint's actor, its sidecar describes the observation, bad input is refused
with one line and nothing written."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tiny_runs import SUBPROCESS_ENV, TINY_TRAIN

from hrc_torchrl.config import assembly_from_cfg, compose_config, make_env, make_env_from_cfg
from hrc_torchrl.learn.checkpoint import load_policy
from hrc_torchrl.learn.dqn import make_qvalue_actor
from hrc_torchrl.live import export as ex
from hrc_torchrl.problem.settings import OBS_MODES

REPO = Path(__file__).resolve().parents[1]
LOWEST = float(torch.finfo(torch.float32).min)
ENV = SUBPROCESS_ENV


def _cli(module: str, *args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True,
                          cwd=REPO, env=ENV, timeout=timeout)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    from hrc_torchrl.train import train

    run = tmp_path_factory.mktemp("export") / "run"
    train(compose_config(TINY_TRAIN), run)  # the CLI's training, without its interpreter start
    assert (run / "checkpoints" / "best.pt").is_file()
    return run


@pytest.fixture(scope="module")
def exported(run_dir) -> dict[str, tuple[Path, str]]:
    """Both formats written by the command line (in one interpreter, tests/cli_batch.py):
    format -> (model file, stdout)."""
    from cli_batch import run_cli_batch

    procs = run_cli_batch("hrc_torchrl.export",
                          [[f"checkpoint={run_dir}", f"format={fmt}", "latency_calls=1000"]
                           for fmt in ex.FORMATS], cwd=REPO, env=ENV, timeout=240)
    out = {}
    for fmt, proc in zip(ex.FORMATS, procs, strict=True):
        assert proc.returncode == 0, proc.stderr[-3000:]
        out[fmt] = (run_dir / "export" / f"policy{ex.FORMATS[fmt]}", proc.stdout)
    return out


def recorded_states(scenario: str, obs_mode: str, n: int, seed: int = 123
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` decision states (observation, action_mask) of the batched env under uniformly
    random valid actions; finished episodes are reset."""
    env = make_env(scenario, num_envs=64, seed=seed, obs_mode=obs_mode)
    td = env.reset()
    obs, masks, count = [], [], 0
    while count < n:
        live = ~td["terminated"].reshape(-1)
        obs.append(td["observation"][live])
        masks.append(td["action_mask"][live])
        count += int(live.sum())
        td = env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
    return torch.cat(obs)[:n], torch.cat(masks)[:n]


def _onnx_run(path: Path):
    import onnx
    import onnxruntime as ort

    proto = onnx.load(str(path))
    onnx.checker.check_model(proto, full_check=True)
    assert {(o.domain, o.version) for o in proto.opset_import} == {("", ex.ONNX_OPSET)}
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["observation", "action_mask"]
    assert [o.name for o in session.get_outputs()] == ["q_values", "action"]
    return lambda o, m: session.run(None, {"observation": o.numpy(), "action_mask": m.numpy()})


def _torchscript_run(path: Path):
    with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript (still supported)
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(str(path))
    return lambda o, m: tuple(t.numpy() for t in module(o, m))


# ----------------------------------------------------------------------------- equivalence
def test_exported_policy_decides_as_the_checkpoint_on_10k_states(run_dir, exported):
    actor, cfg = load_policy(run_dir)
    obs, mask = recorded_states(cfg.scenario.name, cfg.env.obs_mode, 10_240)
    assert obs.shape == (10_240, actor.module[0].module[0].in_features)
    assert mask.all(-1).logical_not().any()  # the states do mask actions out
    with torch.no_grad():
        ref = actor(TensorDict({"observation": obs, "action_mask": mask}, [obs.shape[0]]))
    ref_q, ref_a = ref["action_value"], ref["action"]
    assert not (mask.gather(1, ref_a[:, None]).squeeze(1)).logical_not().any()
    measured = {}
    for fmt, runner in (("onnx", _onnx_run), ("torchscript", _torchscript_run)):
        q, action = runner(exported[fmt][0])(obs, mask)
        q, action = torch.from_numpy(np.asarray(q)), torch.from_numpy(np.asarray(action))
        assert q.dtype == torch.float32 and action.dtype == torch.int64
        assert q.shape == mask.shape and action.shape == (obs.shape[0],)
        assert torch.equal(action, ref_a), fmt  # the argmax of every state
        dq = float((q - ref_q).abs()[mask].max())
        assert dq < 1e-5, (fmt, dq)
        assert (q[~mask] == LOWEST).all(), fmt  # invalid actions: the lowest float32
        assert mask.gather(1, action[:, None]).all(), fmt  # never a masked action
        measured[fmt] = dq
    print(f"max |dQ| on valid actions over {obs.shape[0]} states: {measured}")


def test_cli_prints_verification_and_latency(exported):
    for path, stdout in exported.values():
        assert f"exported {path}" in stdout
        assert "argmax agrees with the checkpoint: yes (4096/4096)" in stdout, stdout
        assert "latency per single state (1000 calls, 1 thread): p50" in stdout, stdout
        print(stdout)


def test_batch_size_is_dynamic(exported):
    env = make_env("high_variance", num_envs=1, seed=0)
    obs, mask = recorded_states("high_variance", "paper", 7)
    for fmt, runner in (("onnx", _onnx_run), ("torchscript", _torchscript_run)):
        run = runner(exported[fmt][0])
        for b in (1, 7):
            q, action = run(obs[:b], mask[:b])
            assert np.asarray(q).shape == (b, env.A) and np.asarray(action).shape == (b,), fmt


@pytest.mark.parametrize(("dueling", "prior", "scenario"), [
    (True, "none", "high_variance"), (False, "makespan", "high_variance"),
    (True, "makespan", "high_variance"), (False, "makespan", "stress")])
def test_dueling_and_residual_networks_export_exactly(dueling, prior, scenario):
    """Exported dueling and residual networks give the actor's Q-values and actions, the
    residual with the rest rule too (``stress``: the recorded states reach folder boundaries)."""
    cfg = compose_config([f"scenario={scenario}", "env.obs_mode=planning",
                          f"network.prior={prior}", f"network.dueling={str(dueling).lower()}"])
    env = make_env_from_cfg(cfg, num_envs=1, seed=0)
    torch.manual_seed(0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, cfg.network, env=env)
    with torch.no_grad():  # the residual's output layer starts at zero: make it matter
        for p in actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    net = actor.module[0].module
    obs, mask = ex.record_states(cfg, 2048, seed=1)
    for fmt in ex.FORMATS:
        model = ex.serialize_policy(ex.MaskedGreedyPolicy(net).eval(), fmt, env.obs_dim, env.A)
        run, runtime = ex.load_runner(model, fmt)
        check = ex.compare(run, runtime, actor, obs, mask)
        assert check.passed and check.max_abs_dq < 1e-5, (fmt, check)


def test_ties_go_to_the_lowest_valid_index_as_in_the_actor():
    env = make_env("high_variance", num_envs=1, seed=0)
    actor = make_qvalue_actor(env.obs_dim, env.action_spec_unbatched, {"num_cells": [8]})
    with torch.no_grad():  # Q = 0 everywhere: every valid action ties
        for p in actor.parameters():
            p.zero_()
    net = actor.module[0].module
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(256, env.A, generator=g) < 0.3
    mask[0] = False  # no valid action: the actor picks 0 (every entry is the lowest float)
    obs = torch.randn(256, env.obs_dim, generator=g)
    expected = torch.where(mask.any(-1), mask.int().argmax(-1), 0)  # first valid index
    for fmt in ex.FORMATS:
        model = ex.serialize_policy(ex.MaskedGreedyPolicy(net).eval(), fmt, env.obs_dim, env.A)
        run, runtime = ex.load_runner(model, fmt)
        _, action = run(obs.numpy(), mask.numpy())
        assert torch.equal(torch.from_numpy(action), expected), fmt
        check = ex.compare(run, runtime, actor, obs, mask)
        assert check.argmax_agrees == 256 and check.chose_invalid == 0, fmt


# ----------------------------------------------------------------------------- the sidecar
def test_sidecar_describes_the_model_and_the_observation(run_dir, exported):
    _, cfg = load_policy(run_dir)
    env = make_env_from_cfg(cfg, num_envs=1, seed=0)
    asm = assembly_from_cfg(cfg)
    for fmt, (path, _) in exported.items():
        side = json.loads(path.with_name(path.name + ".json").read_text())
        assert side["format"] == ex.SIDECAR_FORMAT
        assert side["model"]["file"] == path.name and side["model"]["format"] == fmt
        assert side["model"]["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        assert side["inputs"]["observation"]["shape"] == ["batch", env.obs_dim]
        assert side["inputs"]["action_mask"]["shape"] == ["batch", env.A]
        assert side["outputs"]["q_values"]["masked_value"] == LOWEST
        assert side["obs_mode"] == cfg.env.obs_mode == side["observation"]["obs_mode"]
        assert side["scenario"] == cfg.scenario.name
        assert side["assembly"]["identity"] == asm.identity
        assert side["assembly"]["definition"] == asm.to_dict()
        src = side["source"]["checkpoints"]
        assert [Path(s["file"]).name for s in src] == ["best.pt"]
        assert src[0]["sha256"] == hashlib.sha256(Path(src[0]["file"]).read_bytes()).hexdigest()
        assert side["verification"]["argmax_agrees"] is True
        # the slices tile [0, obs_dim) in order and are the env's layout
        layout = side["observation"]["layout"]
        edges = [tuple(f["slice"]) for f in layout.values()]
        assert edges[0][0] == 0 and edges[-1][1] == env.obs_dim == side["observation"]["obs_dim"]
        assert all(a[1] == b[0] for a, b in zip(edges, edges[1:], strict=False))
        assert {k: tuple(v["slice"]) for k, v in layout.items()} == \
            {k: (s.start, s.stop) for k, s in env.obs_layout.items()}
        for f in layout.values():
            assert len(f["columns"]) == f["slice"][1] - f["slice"][0] and f["meaning"]
        # actions: 0 = rest / placeholder, k = task index k - 1 (its id in the assembly)
        acts = side["actions"]["meanings"]
        assert side["actions"]["num_actions"] == env.A == len(acts)
        assert [a["action"] for a in acts] == list(range(env.A))
        assert [a["task_id"] for a in acts[1:]] == list(asm.task_ids)


def test_sidecar_columns_name_what_the_observation_holds(run_dir, exported):
    """Read the observation through the sidecar alone: cobot times per named task, the agent."""
    path = exported["onnx"][0]
    side = json.loads(path.with_name(path.name + ".json").read_text())
    layout = side["observation"]["layout"]
    times = {t["id"]: t.get("cobot_time") for t in side["assembly"]["definition"]["tasks"]}
    obs, _ = recorded_states(side["scenario"], side["obs_mode"], 64)
    lo, hi = layout["cobot_times"]["slice"]
    want = [times[int(c.split()[1])] for c in layout["cobot_times"]["columns"]]
    assert torch.allclose(obs[:, lo:hi], torch.tensor(want).expand(64, -1))
    lo, hi = layout["agent"]["slice"]
    assert layout["agent"]["columns"] == ["cobot", "operator"]
    assert torch.equal(obs[:, lo:hi].sum(-1), torch.ones(64))


@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_every_observation_mode_is_described(obs_mode):
    env = make_env("high_variance", num_envs=1, seed=0, obs_mode=obs_mode)
    layout = ex.observation_layout(env)
    cols = sum(f["slice"][1] - f["slice"][0] for f in layout.values())
    assert cols == env.obs_dim and list(layout) == list(env.obs_layout)


# ----------------------------------------------------------------------------- bad input
def _files(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*")}


@pytest.mark.parametrize(("args", "fragment"), [
    (["format=onnx", "checkpoint={tmp}/missing.pt"], "checkpoint not found"),
    (["format=onnx", "checkpoint={tmp}"], "no checkpoint"),
    (["format=tflite", "checkpoint={run}"], "format='tflite': expected one of"),
    (["format=onnx", "checkpoint={run}", "out={tmp}/a_file"], "is a file"),
    (["format=onnx", "checkpoint={run}", "out={tmp}/a_file/sub"], "lies under"),
    (["format=onnx", "checkpoint={run}", "name=../escape"], "name='../escape'"),
    (["format=onnx", "checkpoint={run}", "verify_states=0"], "verify_states='0'"),
    (["format=onnx", "checkpoint={run}", "fromat=onnx"], "argument 'fromat=onnx'"),
    (["checkpoint={run}"], "format=... is required"),
    (["format=onnx", "checkpoint={run}", "format=torchscript"], "given twice"),
])
def test_bad_input_one_line_nothing_written(run_dir, tmp_path, capsys, args, fragment):
    (tmp_path / "a_file").write_text("x")
    before_run, before_tmp = _files(run_dir), _files(tmp_path)
    rc = ex.main([a.format(tmp=tmp_path, run=run_dir) for a in args])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error: ") and err.count("\n") == 1 and fragment in err, err
    assert _files(run_dir) == before_run and _files(tmp_path) == before_tmp


def test_bad_input_exit_status_from_the_command_line(tmp_path):
    proc = _cli("hrc_torchrl.export", f"checkpoint={tmp_path}/missing.pt", "format=onnx")
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: checkpoint not found") and \
        proc.stderr.count("\n") == 1, proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_a_model_that_disagrees_is_not_written(run_dir, tmp_path, capsys, monkeypatch):
    real = ex.load_runner

    def off_by_one(model, fmt, **kw):
        run, runtime = real(model, fmt, **kw)
        return (lambda o, m: (run(o, m)[0], (run(o, m)[1] + 1) % m.shape[1])), runtime

    monkeypatch.setattr(ex, "load_runner", off_by_one)
    out = tmp_path / "out"
    rc = ex.main([f"checkpoint={run_dir}", "format=torchscript", f"out={out}",
                  "verify_states=256"])
    err = capsys.readouterr().err
    assert rc == 1 and "nothing was written" in err and err.count("\n") == 1, err
    assert not out.exists()


def test_unknown_network_is_refused():
    with pytest.raises(ex.ExportError, match="cannot export a Q-network of type Linear"):
        ex._network_kinds(torch.nn.Linear(3, 4))


def test_docs_example_builds_the_env_observation_and_runs(run_dir, exported, monkeypatch, capsys):
    """The onnxruntime example of docs/export.md, run next to the exported file: it must build
    the env's own first observation and mask, and print the checkpoint actor's choice."""
    text = (REPO / "docs" / "export.md").read_text()
    code = text.split("## Running the ONNX file with onnxruntime alone")[1]
    code = code.split("```python\n")[1].split("```")[0]
    monkeypatch.chdir(exported["onnx"][0].parent)
    ns: dict = {}
    exec(compile(code, "docs/export.md", "exec"), ns)
    actor, cfg = load_policy(run_dir)
    assert cfg.env.obs_mode == "paper"
    td = make_env(cfg.scenario.name, num_envs=1, seed=0, obs_mode="paper").reset()
    assert td["agent"].item() == 0  # the cobot decides first
    assert torch.equal(torch.from_numpy(ns["obs"]), td["observation"])
    assert torch.equal(torch.from_numpy(ns["mask"]), td["action_mask"])
    with torch.no_grad():
        want = actor(td.select("observation", "action_mask"))["action"].item()
    task_id = ns["side"]["actions"]["meanings"][want]["task_id"]
    assert f"cobot: start task {task_id} (Q = " in capsys.readouterr().out
