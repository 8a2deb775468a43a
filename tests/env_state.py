"""Test helpers: a snapshot of every state tensor of an env, and an exact comparison."""

from __future__ import annotations

from typing import Any

import torch

from hrc_torchrl.sim import HRCSchedulingEnv


def snapshot(env: HRCSchedulingEnv) -> dict[str, Any]:
    """Every entry of ``env.state`` (``"hidden.op_times"``, ...), every other tensor the env holds
    (static tables, the shaping caches) and its RNG state, as copies."""
    leaves = dict(env.state.items(include_nested=True, leaves_only=True))
    out: dict[str, Any] = {(".".join(k) if isinstance(k, tuple) else k): v.clone()
                           for k, v in leaves.items()}
    for k, v in vars(env).items():
        if isinstance(v, torch.Tensor) and not any(v is leaf for leaf in leaves.values()):
            out[f"attr.{k}"] = v.clone()
    out["__rng__"] = env.rng.get_state()
    return out


def assert_same_state(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True, msg=k)
