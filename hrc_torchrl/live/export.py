"""Policy export: a trained greedy policy as one self-contained ONNX or TorchScript file.

The exported model is the checkpoint's Q-network followed by the masking and argmax of its
``QValueActor``, so a controller needs neither this package nor TorchRL to run it::

    inputs   observation  float32 [B, D]   the env's observation (layout in the sidecar)
             action_mask  bool    [B, A]   True where an action is valid
    outputs  q_values     float32 [B, A]   Q(s, a); invalid actions hold MASKED_Q
             action       int64   [B]      argmax of q_values (ties: the lowest index)

``B`` is dynamic; ``D`` and ``A = T + 1`` are fixed by the assembly and ``env.obs_mode`` the
policy was trained with. Invalid actions are set to ``MASKED_Q`` = the lowest finite float32
(``-3.4028234663852886e38``), exactly what TorchRL's ``QValueActor`` writes before its
``torch.argmax``; both ONNX ``ArgMax`` (``select_last_index=0``) and ``torch.argmax`` return the
first maximal index, so the exported action is the actor's action (a row whose mask is all
False gets action 0, like the actor).

Next to the model, ``<model file>.json`` (the sidecar) records the observation layout (field ->
``[start, stop)`` columns, meaning, units, the task or agent of each column), the meaning of
every action (0 = rest or the terminal placeholder, ``k >= 1`` = the task with index ``k - 1``
and its id), the assembly, the scenario, the source checkpoint(s), the SHA-256 of the model
file and the result of the verification that ran before anything was written.

:func:`export_policy` validates every input before it writes anything, checks the serialized
model against the checkpoint's actor on states recorded from the env (random valid actions),
and only then writes the model and the sidecar, each through a temporary file and a rename
(:mod:`hrc_torchrl.files`).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import logging
import os
import re
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn

from hrc_torchrl.errors import ConfigError, short_repr

FORMATS = {"onnx": ".onnx", "torchscript": ".torchscript.pt"}  # format -> model file suffix
SIDECAR_FORMAT = "hrc_torchrl/policy-export-v1"
INPUT_NAMES = ("observation", "action_mask")
OUTPUT_NAMES = ("q_values", "action")
MASKED_Q = float(torch.finfo(torch.float32).min)  # what QValueActor writes at invalid actions
ONNX_OPSET = 18  # onnxruntime >= 1.14 runs it
CHECKPOINT_PREFERENCE = ("best.pt", "final.pt", "last.pt")  # as load_policy resolves a run dir
DEFAULT_NAME = "policy"
DEFAULT_VERIFY_STATES = 4096
DEFAULT_TOLERANCE = 1e-4  # max |ΔQ| (minutes of return) on valid actions the export may differ by
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$")


class ExportError(ValueError):
    """Bad input to an export (format, output folder, name, network); the message says which."""


class VerificationError(RuntimeError):
    """The serialized model does not reproduce the checkpoint's actor; nothing was written."""


# ---------------------------------------------------------------------------- the exported module
class MaskedGreedyPolicy(nn.Module):
    """``(observation [B, D] float32, action_mask [B, A] bool) -> (q_values [B, A], action [B])``.

    ``q_values`` = ``net(observation)`` with invalid actions set to :data:`MASKED_Q`;
    ``action`` = its argmax (int64, first maximal index), as ``QValueActor`` computes them.
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, observation: torch.Tensor, action_mask: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.net(observation)
        q = torch.where(action_mask, q, MASKED_Q)
        return q, torch.argmax(q, dim=-1)


def _network_kinds(net: nn.Module) -> list[str]:
    """The kinds of Q-network this export knows, outermost first; raise for anything else."""
    from torchrl.modules import MLP

    from hrc_torchrl.learn.dqn import DuelingQNet, MeanQNet, ResidualQNet

    if isinstance(net, MeanQNet):
        kinds = [_network_kinds(member) for member in net.nets]
        return ["ensemble_mean"] + sorted({k for ks in kinds for k in ks})
    if isinstance(net, ResidualQNet):
        return ["residual_makespan_prior"] + _network_kinds(net.mlp)
    if isinstance(net, DuelingQNet):
        return ["dueling"]
    if isinstance(net, MLP):
        return ["mlp"]
    raise ExportError(f"cannot export a Q-network of type {type(net).__name__}: supported are "
                      "the MLP, DuelingQNet, ResidualQNet (network.prior=makespan) and MeanQNet "
                      "(an ensemble of those)")


# ---------------------------------------------------------------------------- loading
@dataclass
class LoadedPolicy:
    """A checkpoint's greedy actor with what the export records about it."""

    actor: nn.Module  # QValueActor: observation, action_mask -> action, action_value
    net: nn.Module  # its Q-network: observation [*, D] -> Q [*, A]
    cfg: DictConfig  # the (first member's) resolved training config
    checkpoints: list[Path]  # the resolved checkpoint files
    headers: list[dict[str, Any]]  # per checkpoint: frames, stored assembly (or None)


def load_checkpoint_policy(checkpoints: str | Path | Sequence[str | Path]) -> LoadedPolicy:
    """The greedy actor of one checkpoint (``.pt`` file or run directory, resolved like
    :func:`~hrc_torchrl.learn.checkpoint.load_policy`: ``best.pt``, else ``final.pt``, else
    ``last.pt``) or the mean-Q actor of several (a seed ensemble). Raises ``CheckpointError``,
    ``ConfigError`` or :class:`ExportError` naming the problem."""
    from hrc_torchrl.learn.checkpoint import (
        load_ensemble_policy,
        load_policy,
        read_checkpoint,
        resolve_checkpoint_path,
    )

    items = [checkpoints] if isinstance(checkpoints, str | Path) else list(checkpoints)
    if not items:
        raise ExportError("checkpoint: expected a .pt file or a run directory, got nothing")
    paths = [resolve_checkpoint_path(p, CHECKPOINT_PREFERENCE) for p in items]
    headers = []
    for p in paths:
        ckpt = read_checkpoint(p)
        headers.append({"frames": int(ckpt["counters"]["frames"]),
                        "assembly": ckpt.get("assembly")})
    if len(paths) == 1:
        actor, cfg = load_policy(paths[0])
    else:
        actor, cfgs = load_ensemble_policy(paths)
        cfg = cfgs[0]
    net = actor.module[0].module
    _network_kinds(net)
    return LoadedPolicy(actor, net, cfg, paths, headers)


# ---------------------------------------------------------------------------- recorded states
def record_states(cfg: DictConfig, num_states: int, *, seed: int = 0, num_envs: int = 64
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``num_states`` decision states of the env of ``cfg`` (its scenario, assembly and
    ``env.obs_mode``), reached by uniformly random valid actions from seeded resets:
    ``(observation [n, D] float32, action_mask [n, A] bool)``. Terminal states are not
    decisions and are skipped (finished episodes are reset)."""
    from hrc_torchrl.config import make_env_from_cfg

    if not isinstance(num_states, int) or isinstance(num_states, bool) or num_states < 1:
        raise ExportError(f"verify_states: expected a positive integer, got "
                          f"{short_repr(num_states)}")
    env = make_env_from_cfg(cfg, num_envs=num_envs, seed=seed, device="cpu")
    steps = -(-num_states // num_envs)
    with torch.no_grad():
        td = env.rollout(steps, break_when_any_done=False, auto_reset=True)
    obs = td["observation"].reshape(-1, env.obs_dim)
    mask = td["action_mask"].reshape(-1, env.A)
    return obs[:num_states].contiguous(), mask[:num_states].contiguous()


# ---------------------------------------------------------------------------- serialization
def serialize_policy(policy: MaskedGreedyPolicy, fmt: str, obs_dim: int, num_actions: int
                     ) -> bytes:
    """``policy`` as the bytes of an ONNX model (opset :data:`ONNX_OPSET`, dynamic batch, no
    external data) or of a traced TorchScript module, for inputs ``[B, obs_dim]`` and
    ``[B, num_actions]``."""
    example = (torch.zeros(2, obs_dim), torch.ones(2, num_actions, dtype=torch.bool))
    policy = copy.deepcopy(policy).eval().requires_grad_(False)  # outputs without autograd
    if fmt == "torchscript":
        with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript; it still works
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = torch.jit.trace(policy, example, check_trace=False)
            buf = io.BytesIO()
            torch.jit.save(traced, buf)
        return buf.getvalue()
    batch = torch.export.Dim("batch")
    onnx_logger = logging.getLogger("torch.onnx")
    level = onnx_logger.level
    onnx_logger.setLevel(logging.ERROR)  # "torchvision is not installed" notes
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                policy, example, input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                dynamic_shapes={"observation": {0: batch}, "action_mask": {0: batch}},
                opset_version=ONNX_OPSET, dynamo=True, external_data=False, verbose=False)
    finally:
        onnx_logger.setLevel(level)
    proto = program.model_proto
    proto.producer_name = "hrc_torchrl"
    proto.doc_string = ("Masked greedy Q-policy: observation [B, D] float32, action_mask [B, A] "
                        f"bool -> q_values [B, A] float32 (invalid: {MASKED_Q!r}), action [B] "
                        "int64. Layout: the JSON sidecar.")
    return proto.SerializeToString()


Runner = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def load_runner(model: bytes | str | Path, fmt: str, *, threads: int = 1) -> tuple[Runner, str]:
    """A callable ``(observation [B, D] float32, action_mask [B, A] bool) -> (q_values,
    action)`` on numpy arrays, running an exported model (file or bytes) the way a controller
    would (onnxruntime's CPU provider, or ``torch.jit.load``), and a description of the runtime.
    """
    if isinstance(model, str | Path):
        model = Path(model).read_bytes()
    if fmt == "onnx":
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        session = ort.InferenceSession(model, sess_options=opts,
                                       providers=["CPUExecutionProvider"])

        def run_onnx(obs: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            q, action = session.run(list(OUTPUT_NAMES), {"observation": obs, "action_mask": mask})
            return q, action

        return run_onnx, f"onnxruntime {ort.__version__} (CPUExecutionProvider)"
    with warnings.catch_warnings():  # torch 2.13 deprecates TorchScript in favour of torch.export
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(io.BytesIO(model), map_location="cpu")
    module.eval()

    def run_torchscript(obs: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            q, action = module(torch.from_numpy(obs), torch.from_numpy(mask))
        return q.numpy(), action.numpy()

    return run_torchscript, f"torch {torch.__version__} (torch.jit.load)"


# ---------------------------------------------------------------------------- verification
@dataclass
class Verification:
    """How an exported model compares with the checkpoint's actor on recorded states."""

    states: int
    max_abs_dq: float  # max |ΔQ| over valid actions
    argmax_agrees: int  # states whose exported action is the actor's
    masked_exact: bool  # every invalid action holds MASKED_Q
    chose_invalid: int  # states (with a valid action) whose exported action is invalid
    runtime: str

    @property
    def passed(self) -> bool:
        return self.argmax_agrees == self.states and self.masked_exact and self.chose_invalid == 0

    def as_dict(self) -> dict[str, Any]:
        return {"states": self.states, "max_abs_dq_valid_actions": self.max_abs_dq,
                "argmax_agrees": self.argmax_agrees == self.states,
                "argmax_agreeing_states": self.argmax_agrees,
                "masked_value_exact": self.masked_exact,
                "invalid_actions_chosen": self.chose_invalid, "runtime": self.runtime}


def actor_outputs(actor: nn.Module, obs: torch.Tensor, mask: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The checkpoint actor's masked ``action_value [n, A]`` and ``action [n]``."""
    from tensordict import TensorDict

    with torch.no_grad():
        td = actor(TensorDict({"observation": obs, "action_mask": mask}, [obs.shape[0]]))
    return td["action_value"], td["action"]


def compare(run: Runner, runtime: str, actor: nn.Module, obs: torch.Tensor, mask: torch.Tensor
            ) -> Verification:
    """Run the exported model and the actor on the same states and compare them."""
    ref_q, ref_a = actor_outputs(actor, obs, mask)
    q, action = run(obs.numpy(), mask.numpy())
    q, action = torch.from_numpy(np.asarray(q)), torch.from_numpy(np.asarray(action))
    valid = mask
    dq = (q - ref_q).abs()[valid]
    max_dq = float(dq.max()) if dq.numel() else 0.0
    has_valid = valid.any(-1)
    chosen_ok = valid.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
    return Verification(
        states=int(obs.shape[0]), max_abs_dq=max_dq,
        argmax_agrees=int((action.long() == ref_a.long()).sum()),
        masked_exact=bool((q[~valid] == MASKED_Q).all()),
        chose_invalid=int((has_valid & ~chosen_ok).sum()), runtime=runtime)


def measure_latency(run: Runner, obs: np.ndarray, mask: np.ndarray, calls: int = 1000
                    ) -> dict[str, float]:
    """Per-call wall time of ``run`` on one state (``obs [1, D]``, ``mask [1, A]``):
    p50 / p99 over ``calls`` calls after 50 warm-up calls, in microseconds."""
    for _ in range(50):
        run(obs, mask)
    times = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        run(obs, mask)
        times[i] = time.perf_counter() - t0
    return {"calls": calls, "p50_us": float(np.percentile(times, 50) * 1e6),
            "p99_us": float(np.percentile(times, 99) * 1e6)}


# ---------------------------------------------------------------------------- the sidecar
_FIELDS: dict[str, tuple[str, str]] = {  # observation field -> (meaning, units)
    "cobot_done": ("1 if the cobot has completed that task in the current folder", "0/1"),
    "operator_done": ("1 if the operator has completed that task in the current folder", "0/1"),
    "cobot_busy": ("one-hot of the cobot's task in progress (last column: none)", "0/1"),
    "operator_busy": ("one-hot of the operator's task in progress (last column: none)", "0/1"),
    "cobot_times": ("the cobot's fixed task times", "minutes"),
    "stress": ("the operator's stress level Λ in [0, 1] (0 when stress is disabled)",
               "dimensionless"),
    "agent": ("one-hot of the agent the decision is for", "0/1"),
    "busy_elapsed": ("minutes since each agent started its task in progress (0 when idle)",
                     "minutes"),
    "iteration_clock": ("minutes since the current folder started (at a folder boundary: "
                        "minutes rested since the previous folder ended)", "minutes"),
    "iteration_index": ("index of the current folder divided by the folders per episode",
                        "fraction"),
    "at_boundary": ("1 between two folders (the rest decision), else 0", "0/1"),
    "candidate_regret": ("per task: certainty-equivalent minutes that assigning it to the "
                         "deciding agent adds to the estimated minutes left (0 where the task is "
                         "not a valid action)", "minutes"),
    "minutes_left": ("certainty-equivalent estimate of the minutes left in the episode",
                     "minutes"),
    "pace": ("posterior mean and sd of the log of this operator's pace in the current folder "
             "(0: the population average), from its completed tasks", "log scale"),
    "pace_count": ("operator completions observed this episode / the operator's task count",
                   "folders"),
    "stress_gain": ("the next folder's expected stress gain: the stress rate times the "
                    "operator's expected load in the best split of a fresh folder (plus the "
                    "cobot's work where it stresses too)", "dimensionless"),
}


def _task(assembly, index: int) -> str:
    return f"task {assembly.tasks[index].id}"


def _columns(name: str, assembly) -> list[str] | None:
    """What each column of an observation field refers to (None: a single column)."""
    cobot = [_task(assembly, i) for i in assembly.cobot_tasks]
    operator = [_task(assembly, i) for i in assembly.operator_tasks]
    return {
        "cobot_done": cobot, "operator_done": operator, "cobot_busy": cobot + ["none"],
        "operator_busy": operator + ["none"], "cobot_times": cobot,
        "agent": ["cobot", "operator"], "busy_elapsed": ["cobot", "operator"],
        "candidate_regret": [_task(assembly, i) for i in range(assembly.num_tasks)],
        "pace": ["mean", "sd"],
    }.get(name)


def observation_layout(env) -> dict[str, dict[str, Any]]:
    """The sidecar's layout of ``env``'s observation: field -> ``{"slice": [start, stop),
    "meaning", "units", "columns"}``, in column order (the slices tile ``[0, obs_dim)``)."""
    layout = {}
    for name, sl in env.obs_layout.items():
        if name not in _FIELDS:
            raise ExportError(f"observation field {name!r} (obs_mode={env.obs_mode!r}) has no "
                              "description in hrc_torchrl.live.export; add one before exporting")
        meaning, units = _FIELDS[name]
        cols = _columns(name, env.assembly)
        width = sl.stop - sl.start
        if cols is not None and len(cols) != width:
            raise ExportError(f"observation field {name!r} is {width} columns wide but its "
                              f"description names {len(cols)}")
        layout[name] = {"slice": [sl.start, sl.stop], "meaning": meaning, "units": units,
                        "columns": cols if cols is not None else [name]}
    return layout


def action_meanings(assembly) -> list[dict[str, Any]]:
    """Action ``0``: rest before the next folder (stress scenarios, at a folder boundary; at a
    terminal state the only valid action, a no-op); action ``k >= 1``: task index ``k - 1``."""
    out: list[dict[str, Any]] = [{
        "action": 0, "meaning": "rest before the next folder (valid only at a folder boundary "
        "with stress enabled); at a terminal state the only valid action, a no-op placeholder"}]
    for i, t in enumerate(assembly.tasks):
        agents = [n for n, ok in (("cobot", t.cobot_ok), ("operator", t.operator_ok)) if ok]
        out.append({"action": i + 1, "task_id": t.id, "agents": agents,
                    "meaning": f"the deciding agent starts task {t.id}"})
    return out


def _assembly_of(loaded: LoadedPolicy):
    """The assembly the policy was trained on: the checkpoint's stored one when it has one,
    else the one its config names."""
    from hrc_torchrl.config import assembly_from_cfg
    from hrc_torchrl.problem.assembly import Assembly

    stored = loaded.headers[0]["assembly"]
    if isinstance(stored, dict) and "tasks" in stored:
        return Assembly.from_dict(stored, source=f"checkpoint {str(loaded.checkpoints[0])!r}")
    return assembly_from_cfg(loaded.cfg)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def build_sidecar(loaded: LoadedPolicy, env, fmt: str, model_file: str, model: bytes,
                  verification: Verification) -> dict[str, Any]:
    """The JSON sidecar of an export (see the module docstring and docs/export.md)."""
    import hrc_torchrl
    from hrc_torchrl.problem.assembly import Assembly

    asm: Assembly = _assembly_of(loaded)
    cfg = loaded.cfg
    D, A = int(env.obs_dim), int(env.A)
    return {
        "format": SIDECAR_FORMAT,
        "model": {"file": model_file, "format": fmt, "sha256": _sha256(model),
                  "bytes": len(model),
                  **({"onnx_opset": ONNX_OPSET} if fmt == "onnx" else
                     {"torch_version": torch.__version__})},
        "inputs": {
            "observation": {"dtype": "float32", "shape": ["batch", D]},
            "action_mask": {"dtype": "bool", "shape": ["batch", A],
                            "meaning": "True where the action is valid"}},
        "outputs": {
            "q_values": {"dtype": "float32", "shape": ["batch", A], "masked_value": MASKED_Q,
                         "meaning": "Q(s, a) (expected return: minus minutes, plus shaping); "
                                    "invalid actions hold masked_value, the lowest float32"},
            "action": {"dtype": "int64", "shape": ["batch"],
                       "meaning": "argmax of q_values over the valid actions; ties: the "
                                  "lowest index"}},
        "observation": {"obs_mode": env.obs_mode, "obs_dim": D,
                        "layout": observation_layout(env)},
        "actions": {"num_actions": A, "meanings": action_meanings(asm)},
        "assembly": {"identity": asm.identity, "definition": asm.to_dict()},
        "obs_mode": env.obs_mode,
        "scenario": str(OmegaConf.select(cfg, "scenario.name", default="custom")),
        "iterations": int(env.iterations),
        "network": {"kind": _network_kinds(loaded.net),
                    "config": OmegaConf.to_container(cfg.network, resolve=True)},
        "source": {"checkpoints": [
            {"file": str(p.resolve()), "sha256": _sha256(p.read_bytes()), "frames": h["frames"]}
            for p, h in zip(loaded.checkpoints, loaded.headers, strict=True)]},
        "verification": verification.as_dict(),
        "exported_by": f"hrc_torchrl {hrc_torchrl.__version__}, torch {torch.__version__}",
    }


# ---------------------------------------------------------------------------- output folder
def default_out_dir(checkpoint: Path) -> Path:
    """``<run dir>/export`` for ``<run dir>/checkpoints/<file>.pt``, else ``export/`` beside
    the file."""
    parent = checkpoint.parent
    return (parent.parent if parent.name == "checkpoints" else parent) / "export"


def check_out_dir(out: str | Path) -> Path:
    """``out`` as a folder this process can create or write into; raise :class:`ExportError`
    otherwise. Creates nothing."""
    out = Path(out)
    probe = out
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        what = "is" if probe == out else f"lies under {str(probe)!r}, which is"
        raise ExportError(f"out={str(out)!r}: {what} a file, expected a folder to write the "
                          "model and its sidecar into")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ExportError(f"out={str(out)!r}: {str(probe)!r} is not writable")
    return out


# ---------------------------------------------------------------------------- the export
@dataclass
class ExportResult:
    model_path: Path
    sidecar_path: Path
    export_seconds: float  # building and serializing the model (not loading, not verifying)
    verification: Verification
    sidecar: dict[str, Any] = field(repr=False)
    cfg: DictConfig | None = field(default=None, repr=False)  # the policy's training config


def export_policy(checkpoint: str | Path | Sequence[str | Path], fmt: str,
                  out_dir: str | Path | None = None, *, name: str = DEFAULT_NAME,
                  verify_states: int = DEFAULT_VERIFY_STATES, seed: int = 0,
                  tolerance: float = DEFAULT_TOLERANCE) -> ExportResult:
    """Export the greedy policy of ``checkpoint`` (a ``.pt`` file or run directory; several:
    their mean-Q ensemble) as ``<out_dir>/<name>.onnx`` or ``<name>.torchscript.pt`` plus
    ``<model file>.json``.

    ``out_dir`` defaults to :func:`default_out_dir` of the (single) checkpoint. The serialized
    model is run (onnxruntime CPU / ``torch.jit.load``) on ``verify_states`` states recorded
    with ``seed`` and must give the actor's action on every one, ``MASKED_Q`` at every invalid
    action and Q within ``tolerance`` at every valid one; otherwise :class:`VerificationError`.
    Bad input raises :class:`ExportError`, ``CheckpointError`` or ``ConfigError``. Nothing is
    written unless all checks pass; an existing export of the same name is replaced atomically.
    """
    from hrc_torchrl.config import make_env_from_cfg
    from hrc_torchrl.files import write_bytes, write_json

    if fmt not in FORMATS:
        raise ExportError(f"format={short_repr(fmt)}: expected one of {list(FORMATS)}")
    if not isinstance(name, str) or not _NAME.match(name):
        raise ExportError(f"name={short_repr(name)}: expected a plain file name (letters, digits, "
                          "'.', '_', '-'; at most 100 characters)")
    if not isinstance(verify_states, int) or isinstance(verify_states, bool) or verify_states < 1:
        raise ExportError(f"verify_states: expected a positive integer, got "
                          f"{short_repr(verify_states)}")
    many = not isinstance(checkpoint, str | Path)
    if out_dir is None and many and len(checkpoint) > 1:
        raise ExportError("out: an ensemble export needs out=<folder> (no run directory is "
                          "its natural home)")
    if out_dir is not None:
        out = check_out_dir(out_dir)
    if fmt == "onnx":
        _require_onnx()
    loaded = load_checkpoint_policy(checkpoint)
    if out_dir is None:
        out = check_out_dir(default_out_dir(loaded.checkpoints[0]))
    env = make_env_from_cfg(loaded.cfg, num_envs=1, seed=0, device="cpu")
    observation_layout(env)  # every field described, before any work

    t0 = time.perf_counter()
    policy = MaskedGreedyPolicy(loaded.net).eval()
    try:
        model = serialize_policy(policy, fmt, env.obs_dim, env.A)
    except Exception as exc:
        raise ExportError(f"format={fmt}: the network ({'/'.join(_network_kinds(loaded.net))}) "
                          f"could not be exported ({type(exc).__name__}: "
                          f"{str(exc).strip().splitlines()[0][:300] if str(exc).strip() else ''})"
                          ) from None
    export_seconds = time.perf_counter() - t0

    run, runtime = load_runner(model, fmt)
    obs, mask = record_states(loaded.cfg, verify_states, seed=seed)
    check = compare(run, runtime, loaded.actor, obs, mask)
    if not check.passed or check.max_abs_dq > tolerance:
        raise VerificationError(
            f"the exported {fmt} model differs from the checkpoint's actor on {check.states} "
            f"states: argmax agrees on {check.argmax_agrees}, max |ΔQ| {check.max_abs_dq:.3g} "
            f"(tolerance {tolerance:g}), invalid actions chosen {check.chose_invalid}, masked "
            f"value exact: {check.masked_exact}; nothing was written")

    model_path = out / f"{name}{FORMATS[fmt]}"
    sidecar_path = model_path.with_name(model_path.name + ".json")
    sidecar = build_sidecar(loaded, env, fmt, model_path.name, model, check)
    sidecar["verification"]["seed"] = seed
    sidecar["verification"]["tolerance"] = tolerance
    write_bytes(model_path, model)
    if _sha256(model_path.read_bytes()) != sidecar["model"]["sha256"]:
        model_path.unlink(missing_ok=True)
        raise VerificationError(f"{str(model_path)!r} does not read back as written; removed")
    try:
        write_json(sidecar_path, sidecar)
    except BaseException:
        model_path.unlink(missing_ok=True)
        raise
    return ExportResult(model_path, sidecar_path, export_seconds, check, sidecar, loaded.cfg)


def _require_onnx() -> None:
    missing = []
    for module in ("onnx", "onnxscript", "onnxruntime"):
        try:
            __import__(module)
        except ImportError:
            missing.append(module)
    if missing:
        raise ExportError(f"format=onnx needs the packages {missing} (pip install "
                          "'hrc_torchrl[export]')")


# ---------------------------------------------------------------------------- command line
USAGE = ("usage: python -m hrc_torchrl.export checkpoint=<run dir or .pt>[,<more for an "
         "ensemble>] format=onnx|torchscript [out=<folder>] [name=policy] "
         f"[verify_states={DEFAULT_VERIFY_STATES}] [seed=0] [latency_calls=1000]")
_KEYS = ("checkpoint", "format", "out", "name", "verify_states", "seed", "latency_calls")


def parse_args(argv: Sequence[str]) -> dict[str, str]:
    """``key=value`` arguments -> a mapping; raise :class:`ExportError` for anything else."""
    args: dict[str, str] = {}
    for token in argv:
        key, sep, value = token.partition("=")
        if not sep or key not in _KEYS:
            raise ExportError(f"argument {token!r}: expected key=value with key one of "
                              f"{list(_KEYS)}")
        if key in args:
            raise ExportError(f"argument {key!r} given twice ({args[key]!r} and {value!r})")
        args[key] = value
    for key in ("checkpoint", "format"):
        if not args.get(key):
            raise ExportError(f"{key}=... is required; {USAGE}")
    return args


def _int_arg(args: dict[str, str], key: str, default: int, minimum: int) -> int:
    if key not in args:
        return default
    try:
        value = int(args[key])
    except ValueError:
        value = None
    if value is None or value < minimum:
        raise ExportError(f"{key}={args[key]!r}: expected an integer >= {minimum}")
    return value


def main(argv: Sequence[str]) -> int:
    """The ``python -m hrc_torchrl.export`` command: 0 = exported and verified, 2 = bad input
    (one line on stderr, nothing written), 1 = the export does not reproduce the checkpoint."""
    import sys

    from hrc_torchrl.errors import AssemblyError
    from hrc_torchrl.learn.checkpoint import CheckpointError

    if any(a in ("-h", "--help") for a in argv):
        print(USAGE)
        return 0
    try:
        args = parse_args(argv)
        verify_states = _int_arg(args, "verify_states", DEFAULT_VERIFY_STATES, 1)
        seed = _int_arg(args, "seed", 0, 0)
        latency_calls = _int_arg(args, "latency_calls", 1000, 0)
        paths = [p for p in args["checkpoint"].split(",") if p]
        result = export_policy(paths[0] if len(paths) == 1 else paths, args["format"],
                               args.get("out") or None, name=args.get("name", DEFAULT_NAME),
                               verify_states=verify_states, seed=seed)
    except (ExportError, CheckpointError, ConfigError, AssemblyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except VerificationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    v, side = result.verification, result.sidecar
    print(f"exported {result.model_path} ({side['model']['format']}, "
          f"{side['model']['bytes'] / 1024:.1f} KiB, {'/'.join(side['network']['kind'])}) in "
          f"{result.export_seconds:.2f} s; sidecar {result.sidecar_path}")
    print(f"verified on {v.states} recorded states with {v.runtime}: max |ΔQ| on valid actions "
          f"{v.max_abs_dq:.3g}; argmax agrees with the checkpoint: "
          f"{'yes' if v.argmax_agrees == v.states else 'NO'} ({v.argmax_agrees}/{v.states})")
    if latency_calls:
        torch.set_num_threads(1)  # TorchScript on one thread, like the onnxruntime session
        run, _ = load_runner(result.model_path, side["model"]["format"])
        obs, mask = record_states(result.cfg, 1, seed=seed)
        lat = measure_latency(run, obs.numpy(), mask.numpy(), latency_calls)
        print(f"latency per single state ({latency_calls} calls, 1 thread): "
              f"p50 {lat['p50_us']:.1f} µs, p99 {lat['p99_us']:.1f} µs")
    return 0
