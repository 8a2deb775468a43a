"""Test helpers: a snapshot of every state tensor of an env, and an exact comparison."""

from __future__ import annotations

from typing import Any

import torch

from hrc_torchrl.sim import HRCSchedulingEnv


def snapshot(env: HRCSchedulingEnv) -> dict[str, Any]:
    """Every state tensor of the env (and its RNG)."""
    out: dict[str, Any] = {k: v.clone() for k, v in vars(env).items()
                           if isinstance(v, torch.Tensor)}
    out["__rng__"] = env.rng.get_state()
    return out


def assert_same_state(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, equal_nan=True, msg=k)
