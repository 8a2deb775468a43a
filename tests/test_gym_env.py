"""The Gymnasium env (:mod:`hrc_torchrl.sim.gym_env`): Gymnasium and TorchRL API compliance, and
step-by-step equivalence with the batched ``HRCSchedulingEnv`` (same seed, same actions -> the same
observations, masks, rewards and episode statistics, bit for bit)."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from torchrl.data import Binary
from torchrl.envs import ActionMask, GymWrapper, TransformedEnv, check_env_specs
from torchrl.envs.gym_like import default_info_dict_reader

from hrc_torchrl.config import (
    SCENARIOS,
    compose_config,
    make_env,
    make_folder_env,
    problem_from_cfg,
    register_envs,
)
from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import GaussianTimeModel
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.sim import HRCSchedulingEnv, StressConfig
from hrc_torchrl.sim.gym_env import ENV_ID, FolderAssemblyEnv

STATS = ("total_time", "iteration_times", "iteration_stress", "num_rests", "num_steps",
         "steps_above_threshold", "episode_return")


Policy = Callable[[np.ndarray, np.random.Generator], int]
POLICIES: dict[str, Policy] = {
    # lowest valid action: rests whenever allowed (up to max_consecutive_rests) in the stress setup
    "lowest": lambda m, rng: int(np.flatnonzero(m)[0]),
    "highest": lambda m, rng: int(np.flatnonzero(m)[-1]),  # never rests
    "random": lambda m, rng: int(rng.choice(np.flatnonzero(m))),
}


def lockstep(batched: HRCSchedulingEnv, env: FolderAssemblyEnv, seed: int, policy: Policy,
             episodes: int = 2) -> list[dict]:
    """Drive both envs with the same actions; assert equality at every step. The first episode
    starts from ``reset(seed=seed)``, later ones from an unseeded reset (the generator goes on)."""
    rng = np.random.default_rng(seed)
    finals = []
    for ep in range(episodes):
        td = batched.reset()
        obs, info = env.reset(seed=seed if ep == 0 else None)
        np.testing.assert_array_equal(env.operator_times, batched.op_times[0].numpy())
        ret, steps = 0.0, 0
        while True:
            mask = td["action_mask"][0].numpy()
            np.testing.assert_array_equal(obs, td["observation"][0].numpy())
            np.testing.assert_array_equal(info["action_mask"], mask)
            np.testing.assert_array_equal(env.action_masks(), mask)
            assert env.agent == int(td["agent"][0])
            action = policy(mask, rng)
            waits = action == 0 and not bool(batched.state["at_boundary"][0])
            td["action"] = torch.tensor([action])
            td = batched.step(td)["next"]
            obs, reward, terminated, truncated, info = env.step(action)
            steps += not waits  # a wait is not a decision step
            assert reward == float(td["reward"][0, 0])
            assert terminated == bool(td["terminated"][0, 0]) and truncated is False
            ret += reward
            if terminated:
                break
            assert set(info) == {"action_mask"}
        np.testing.assert_array_equal(obs, td["observation"][0].numpy())
        assert set(info) == {"action_mask", *STATS}
        for key in STATS:
            np.testing.assert_array_equal(info[key], td["episode", key][0].numpy(), err_msg=key)
        assert info["num_steps"] == steps
        assert info["episode_return"] == pytest.approx(ret, rel=1e-5)
        finals.append(info)
    return finals


# ---- equivalence with the batched env ---------------------------------------------------------------
@pytest.mark.parametrize("obs_mode", ["paper", "extended"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_same_trajectory_as_batched_env(scenario: str, obs_mode: str) -> None:
    env = make_folder_env(scenario, obs_mode=obs_mode)
    batched = make_env(scenario, num_envs=1, seed=0, obs_mode=obs_mode)
    runs = ((0, "lowest"), (1, "highest"), (2, "random"), (3, "random"))
    for seed, name in runs[:3] if scenario == "stress" else runs:  # stress: 300 steps an episode
        batched.set_seed(seed)  # = make_env(..., seed=seed): the generator is seeded with it
        finals = lockstep(batched, env, seed, POLICIES[name],
                          episodes=1 if scenario == "stress" else 2)  # 300 steps an episode
        if scenario == "stress" and name == "lowest":  # rests at every boundary, capped at 10
            assert finals[0]["num_rests"] == 10 * (env.iterations - 1)
        if scenario != "stress":
            assert finals[0]["total_time"] == pytest.approx(-finals[0]["episode_return"], rel=1e-6)


@pytest.mark.parametrize("overrides,reward,policy", [
    (["scenario.stress.rest_mode=subtract", "scenario.stress.eta=0.05"], None, "lowest"),
    (["scenario.stress.source=both", "scenario.stress.rate=0.2"], None, "random"),  # Λ clamps
    (["scenario.stress.max_consecutive_rests=2", "reward.base=task_duration"], None, "lowest"),
    (["scenario.stress.allow_rest=false"], "elapsed", "random"),
    ([], "task_duration", "random"),
])
def test_same_trajectory_stress_variants(overrides: list[str], reward: str | None,
                                         policy: str) -> None:
    env = make_folder_env("stress", reward=reward, obs_mode="extended", overrides=overrides)
    batched = make_env("stress", num_envs=1, seed=4, reward=reward, obs_mode="extended",
                       overrides=overrides)
    lockstep(batched, env, 4, POLICIES[policy], episodes=1)


def test_same_trajectory_with_precedence_and_ties() -> None:
    """A tiny assembly with a precedence pair, two folders with rests: both envs of one Problem
    are twins. sigma=0 with binary-fraction times makes cobot and operator finish together."""
    asm = Assembly.from_dict({"name": "prec4", "tasks": [
        {"id": 1, "agents": ["cobot"], "cobot_time": 0.5},
        {"id": 2, "agents": ["operator"], "operator_mean": 0.5},
        {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 1.0, "operator_mean": 0.5},
        {"id": 4, "agents": ["cobot", "operator"], "cobot_time": 0.25, "operator_mean": 0.75},
    ], "precedence": [[1, 2], [1, 4]]})
    for sigma in (0.0, 0.1):
        for seed, name in ((0, "lowest"), (1, "highest"), (2, "random")):
            problem = Problem(asm, GaussianTimeModel(asm, sigma=sigma), iterations=3,
                              stress=StressConfig(enabled=True, rate=0.3), obs_mode="extended")
            batched = HRCSchedulingEnv(problem, seed=seed)
            lockstep(batched, FolderAssemblyEnv(problem), seed, POLICIES[name])


@pytest.mark.parametrize("scenario", ["low_variance", "stress"])
def test_same_trajectory_with_waiting(scenario: str) -> None:
    """Both envs implement the same wait action (``env.waiting=true``); ``lowest`` waits
    whenever it may (and rests at every boundary in the stress setup)."""
    env = make_folder_env(scenario, obs_mode="extended", overrides=["env.waiting=true"])
    batched = make_env(scenario, num_envs=1, seed=0, obs_mode="extended", waiting=True)
    for seed, name in ((0, "lowest"), (1, "random")):
        batched.set_seed(seed)
        lockstep(batched, env, seed, POLICIES[name], episodes=1)


def test_same_trajectory_with_waiting_and_precedence() -> None:
    asm = Assembly.from_dict({"name": "wait4", "tasks": [
        {"id": 1, "agents": ["operator"], "operator_mean": 1.0},
        {"id": 2, "agents": ["cobot"], "cobot_time": 0.25},
        {"id": 3, "agents": ["cobot", "operator"], "cobot_time": 3.0, "operator_mean": 0.5},
        {"id": 4, "agents": ["cobot"], "cobot_time": 0.25},
    ], "precedence": [[1, 2]]})
    for sigma in (0.0, 0.1):
        for seed, name in ((0, "lowest"), (1, "highest"), (2, "random"), (3, "random")):
            problem = Problem(asm, GaussianTimeModel(asm, sigma=sigma), iterations=3,
                              stress=StressConfig(enabled=True, rate=0.3), obs_mode="extended",
                              waiting=True)
            batched = HRCSchedulingEnv(problem, seed=seed)
            lockstep(batched, FolderAssemblyEnv(problem), seed, POLICIES[name])


def test_from_cfg_matches_scenario_constructor() -> None:
    cfg = compose_config(["scenario=bimodal", "env.obs_mode=extended"])
    a, b = FolderAssemblyEnv(problem_from_cfg(cfg, device="cpu")), make_folder_env("bimodal", obs_mode="extended")
    np.testing.assert_array_equal(a.reset(seed=7)[0], b.reset(seed=7)[0])
    np.testing.assert_array_equal(a.operator_times, b.operator_times)


# ---- Gymnasium API ----------------------------------------------------------------------------------
@pytest.mark.parametrize("obs_mode", ["paper", "extended"])
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_gymnasium_check_env(scenario: str, obs_mode: str) -> None:
    # check_env steps with unmasked action_space.sample() draws: with the default
    # invalid_action="terminate" a forbidden one ends the episode (flagged in info). The
    # observation space is bounded: no warning at all, none about infinite bounds.
    env = gym.make(ENV_ID, scenario=scenario, obs_mode=obs_mode)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not [str(w.message) for w in caught], [str(w.message) for w in caught]
    space = env.observation_space
    assert np.isfinite(space.high).all() and (space.low == 0).all()
    assert env.observation_space.shape == ((70,) if obs_mode == "paper" else (75,))
    assert env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Discrete(21)


def test_registered_and_make_passes_kwargs() -> None:
    register_envs()  # idempotent: no re-registration warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        register_envs()
    env = gym.make(ENV_ID, scenario="bimodal")
    assert isinstance(env.unwrapped, FolderAssemblyEnv)
    assert env.unwrapped.operator_model.mixture_prob == pytest.approx(0.1)
    obs, info = env.reset(seed=0)
    assert obs.shape == (70,) and obs.dtype == np.float32 and obs in env.observation_space
    mask = env.get_wrapper_attr("action_masks")()  # how sb3-contrib reads it through wrappers
    np.testing.assert_array_equal(mask, info["action_mask"])
    assert mask.dtype == bool and mask.shape == (21,)


def test_reset_seed_reproducible_and_same_times_as_batched_env() -> None:
    env = make_folder_env("high_variance")
    o1, _ = env.reset(seed=11)
    t1 = env.operator_times
    t2 = (env.reset(), env.operator_times)[1]  # unseeded: the next episode of the same stream
    o3, _ = env.reset(seed=11)
    np.testing.assert_array_equal(o1, o3)
    np.testing.assert_array_equal(t1, env.operator_times)
    assert not np.array_equal(t1, t2, equal_nan=True)
    env.reset(seed=12)
    assert not np.array_equal(t1, env.operator_times, equal_nan=True)
    batched = make_env("high_variance", num_envs=1, seed=11)
    batched.reset()
    np.testing.assert_array_equal(t1, batched.op_times[0].numpy())
    batched.reset()
    np.testing.assert_array_equal(t2, batched.op_times[0].numpy())
    # two fresh unseeded envs differ (seeded from entropy), each reproducible by its seed
    a, b = make_folder_env("high_variance"), make_folder_env("high_variance")
    a.reset(), b.reset()
    assert not np.array_equal(a.operator_times, b.operator_times, equal_nan=True)


def test_action_masks_fresh_and_equal_to_info() -> None:
    env = make_folder_env("stress")
    obs, info = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(100):
        m = env.action_masks()
        np.testing.assert_array_equal(m, info["action_mask"])
        assert m is not info["action_mask"]
        m[:] = True  # the caller owns the array: the env's mask is unaffected
        info["action_mask"][0] = not info["action_mask"][0]
        mask = env.action_masks()
        assert not mask.all()
        obs, _, terminated, _, info = env.step(POLICIES["random"](mask, rng))
        assert not terminated


def test_invalid_action_raises_and_leaves_state_unchanged() -> None:
    env = make_folder_env("stress", invalid_action="raise")
    obs, info = env.reset(seed=0)
    mask = info["action_mask"]
    assert not mask[0] and not mask[1]  # no rest mid-folder; task 1 is operator-only
    for bad in (0, 1, 21, -1):
        with pytest.raises(ValueError, match="not allowed by the action mask"):
            env.step(bad)
    for bad in (1.0, True, np.array([7, 8])):
        with pytest.raises(TypeError):
            env.step(bad)
    np.testing.assert_array_equal(env.action_masks(), mask)
    # the state is untouched: the next valid step matches the batched env's
    batched = make_env("stress", num_envs=1, seed=0)
    td = batched.reset()
    td["action"] = torch.tensor([7])
    out = batched.step(td)["next"]
    obs2, r, *_ = env.step(np.int64(7))
    np.testing.assert_array_equal(obs2, out["observation"][0].numpy())
    assert r == float(out["reward"][0, 0])


def test_terminated_episode_takes_only_the_noop() -> None:
    env = make_folder_env("low_variance", invalid_action="raise")
    _, info = env.reset(seed=0)
    terminated = False
    while not terminated:
        obs, _, terminated, _, info = env.step(int(np.flatnonzero(info["action_mask"])[0]))
    np.testing.assert_array_equal(info["action_mask"], np.eye(21, dtype=bool)[0])
    obs2, r, term2, trunc2, info2 = env.step(0)
    assert (r, term2, trunc2) == (0.0, True, False)
    np.testing.assert_array_equal(obs, obs2)
    assert info2["total_time"] == info["total_time"]
    with pytest.raises(ValueError, match="terminated"):
        env.step(7)
    env.invalid_action = "terminate"  # there, any other action ends the episode flagged
    obs3, r, term3, _, info3 = env.step(7)
    assert (r, term3, info3["invalid_action"], info3["action"]) == (0.0, True, True, 7)
    np.testing.assert_array_equal(obs3, obs)


def _state(env: FolderAssemblyEnv) -> dict:
    """Every piece of an episode's state (copies)."""
    return {k: (v.copy() if isinstance(v, np.ndarray) else list(v) if isinstance(v, list) else v)
            for k, v in vars(env).items() if k.startswith("_") and k not in ("_np_random",)
            and not callable(v)}


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], np.ndarray):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        elif not isinstance(a[k], torch.Generator):
            assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), k


@pytest.mark.parametrize("bad", [0, 1, 21, -1, 10**6])
def test_invalid_action_terminates_flagged_and_changes_nothing(bad: int) -> None:
    """The default ``invalid_action="terminate"``: reward 0, terminated, the flag and the action
    in ``info``, the state untouched; the episode is over until ``reset``."""
    env = make_folder_env("stress")
    assert env.invalid_action == "terminate"
    obs, info = env.reset(seed=0)
    for a in (7, 8):  # a few valid steps first: a state with a task in progress
        obs, _, _, _, info = env.step(a)
    assert bad not in set(np.flatnonzero(info["action_mask"]).tolist())
    before = _state(env)
    obs2, r, terminated, truncated, info2 = env.step(bad)
    assert (r, terminated, truncated) == (0.0, True, False)
    assert type(r) is float
    assert info2["invalid_action"] is True and info2["action"] == bad
    assert set(info2) == {"action_mask", "invalid_action", "action"}  # no episode statistics
    np.testing.assert_array_equal(obs2, obs)
    np.testing.assert_array_equal(info2["action_mask"], info["action_mask"])
    after = _state(env)
    after.pop("_ended_invalid"), before.pop("_ended_invalid")
    after.pop("_last_invalid"), before.pop("_last_invalid", None)
    _assert_same(before, after)
    with pytest.raises(gym.error.ResetNeeded, match="forbidden action"):
        env.step(int(np.flatnonzero(info["action_mask"])[0]))
    # a reset starts a normal episode, the same as a fresh env's
    np.testing.assert_array_equal(env.reset(seed=0)[0], make_folder_env("stress").reset(seed=0)[0])
    assert not env.step(7)[2]
    with pytest.raises(TypeError):  # not an integer: an error in every mode
        env.step(1.5)


def test_stable_baselines3_check_env() -> None:
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_checker.check_env(make_folder_env("stress"), warn=True)
    assert not [str(w.message) for w in caught], [str(w.message) for w in caught]


def test_resample_mode_replaces_forbidden_actions_deterministically() -> None:
    def run(seed: int) -> list[float]:
        env = make_folder_env("high_variance", invalid_action="resample")
        env.reset(seed=seed)
        rewards, terminated = [], False
        while not terminated:
            _, r, terminated, _, _ = env.step(1)  # task 1 is operator-only: often forbidden
            rewards.append(r)
        return rewards

    a, b = run(5), run(5)
    assert a == b and len(a) == 20


def test_bad_constructor_arguments() -> None:
    from hrc_torchrl.errors import ConfigError

    with pytest.raises(ConfigError, match=r"invalid_action: expected one of \['terminate', "
                       r"'raise', 'resample'\], got 'ignore'"):
        make_folder_env(invalid_action="ignore")
    with pytest.raises(ConfigError, match="render_mode"):
        make_folder_env(render_mode="human")
    with pytest.raises(ConfigError, match="scenario"):
        make_folder_env("nope")
    with pytest.raises(TypeError, match="expected a hrc_torchrl.problem.problem.Problem"):
        FolderAssemblyEnv(make_env("low_variance"))
    problem = problem_from_cfg(compose_config(["scenario=low_variance"]))
    problem.operator_model.to("meta")  # (a fresh problem: the cached ones are shared)
    with pytest.raises(ConfigError, match="operator model is on meta"):
        FolderAssemblyEnv(problem)
    with pytest.raises(gym.error.ResetNeeded):
        make_folder_env("low_variance").step(7)


def test_sync_vector_env_autoreset() -> None:
    n = 4
    venv = gym.vector.SyncVectorEnv([lambda: make_folder_env("low_variance")] * n)
    _, info = venv.reset(seed=list(range(n)))
    rng = np.random.default_rng(0)
    finished = 0
    for _ in range(60):
        masks = info["action_mask"]
        assert masks.shape == (n, 21) and masks.any(1).all()
        actions = (rng.random(masks.shape) * masks).argmax(1)
        _, _, terminated, _, info = venv.step(actions)
        if terminated.any():
            assert info["_total_time"][terminated].all()
            assert (info["total_time"][terminated] > 4.0).all()
        finished += int(terminated.sum())
    assert finished >= n * 2  # 20 steps per episode, and an autoreset step after each
    venv.close()


# ---- TorchRL ----------------------------------------------------------------------------------------
def torchrl_env(env: FolderAssemblyEnv) -> TransformedEnv:
    """``GymWrapper`` reading ``info["action_mask"]``, with ``ActionMask`` so that random actions
    respect it."""
    wrapped = GymWrapper(env, categorical_action_encoding=True)
    wrapped.set_info_dict_reader(default_info_dict_reader(
        ["action_mask"], spec=[Binary(env.A, shape=(env.A,), dtype=torch.bool)]))
    return TransformedEnv(wrapped, ActionMask())


@pytest.mark.parametrize("scenario,obs_mode", [("high_variance", "paper"), ("stress", "extended")])
def test_torchrl_gym_wrapper_check_env_specs(scenario: str, obs_mode: str) -> None:
    env = torchrl_env(make_folder_env(scenario, obs_mode=obs_mode))
    check_env_specs(env, seed=0)
    roll = env.rollout(400, break_when_any_done=True)
    assert bool(roll["next", "terminated"][-1])
    picked = roll["action_mask"].gather(-1, roll["action"].unsqueeze(-1))
    assert picked.all()
