"""The certainty-equivalent makespan estimate: hand-computed values, potential-based shaping (the
return moves by a constant for every policy), the planning observation, and where it is refused."""

from __future__ import annotations

import itertools

import pytest
import torch
from test_env import TINY4, act, tiny_env

from hrc_torchrl.config import compose_config, make_env, make_env_from_cfg, make_folder_env
from hrc_torchrl.errors import ConfigError
from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import GaussianTimeModel
from hrc_torchrl.problem.problem import Problem
from hrc_torchrl.sim import HRCSchedulingEnv, RewardConfig
from hrc_torchrl.sim.makespan_estimate import MakespanPotential, PerEnvMakespanPotential


def brute_force_left(cob, mu, excl_c, excl_o, common, free_c, free_o, now):
    """min over every split of the common tasks of max(cobot end, operator end) - now."""
    best = float("inf")
    for bits in itertools.product((0, 1), repeat=len(common)):
        end_c = free_c + excl_c + sum(cob[j] for j, b in zip(common, bits, strict=True) if not b)
        end_o = free_o + excl_o + sum(mu[j] for j, b in zip(common, bits, strict=True) if b)
        best = min(best, max(end_c, end_o))
    return best - now


def test_tiny_assembly_by_hand():
    env = tiny_env(TINY4, obs_mode="planning")
    td = env.reset()
    lay = env.obs_layout
    # at t = 0 the best split gives task 4 to the operator: max(0.25 + 0.75, 0.5 + 0.25) = 1.0
    assert td["observation"][0, lay["minutes_left"]].item() == pytest.approx(1.0)
    assert env.estimate.fresh_iteration == pytest.approx(1.0)
    # cobot deciding: task 2 (its own) and task 3 keep 1.0; task 4 on the cobot costs 0.5 more;
    # task 1 is the operator's (not valid): 0
    assert td["observation"][0, lay["candidate_regret"]].tolist() == pytest.approx(
        [0.0, 0.0, 0.0, 0.5])
    td = act(env, td, [3])  # cobot takes task 3 (0.75): the operator decides at t = 0
    assert int(td["agent"][0]) == 1
    assert td["observation"][0, lay["minutes_left"]].item() == pytest.approx(1.0)


def test_estimate_matches_brute_force_and_regret_is_nonnegative():
    """On random states of the default folder: __call__ equals a brute-force enumeration, every
    valid candidate's regret is >= 0 and the deciding agent's exclusive tasks have regret 0."""
    env = make_env("high_variance", num_envs=64, seed=5, obs_mode="planning")
    est = env.estimate
    cob, mu = est.cob.tolist(), est.mu.tolist()
    common = est.common_idx.tolist()
    feas = env.feasible
    td = env.reset()
    checked = 0
    for _ in range(25):
        left = est()
        fc, fo = est.free_times()
        rem = ~env.done & ~env.in_progress
        for i in range(0, 64, 7):
            if bool(env.terminated[i]):
                continue
            r = rem[i].tolist()
            excl_c = sum(cob[j] for j in range(env.T) if r[j] and feas[0, j] and not feas[1, j])
            excl_o = sum(mu[j] for j in range(env.T) if r[j] and feas[1, j] and not feas[0, j])
            want = brute_force_left(cob, mu, excl_c, excl_o, [j for j in common if r[j]],
                                    float(fc[i]), float(fo[i]), float(env.clock[i]))
            assert float(left[i]) == pytest.approx(want, abs=1e-9)
            checked += 1
        regret = td["observation"][:, env.obs_layout["candidate_regret"]]
        valid = td["action_mask"][:, 1:]
        assert (regret[valid] >= -1e-5).all()
        own = feas[td["agent"]] & ~(feas[0] & feas[1])  # exclusive tasks of the deciding agent
        assert regret[valid & own].abs().max() < 1e-5
        td["action"] = env.rand_action(td)["action"]
        td = env.step_and_maybe_reset(td)[1]
    assert checked > 50


@pytest.mark.parametrize("scenario", ["high_variance", "bimodal", "stress"])
def test_shaping_moves_every_return_by_the_same_constant(scenario):
    """Potential-based shaping with γ = 1: shaped return = unshaped return + minutes_left(s_0),
    the same constant for every episode and every (here: random) policy."""
    plain = make_env_from_cfg(compose_config([f"scenario={scenario}"]), num_envs=48, seed=3)
    shaped = make_env_from_cfg(compose_config([f"scenario={scenario}", "reward.shaping=makespan"]),
                               num_envs=48, seed=3)
    const = shaped.estimate.fresh_iteration * shaped.iterations
    returns = []
    for env in (plain, shaped):
        td = env.reset()
        gen = torch.Generator().manual_seed(1)
        while not bool(td["done"].all()):
            noise = torch.rand(td["action_mask"].shape, generator=gen)
            td["action"] = (noise * td["action_mask"]).argmax(-1)
            td = env.step(td)["next"]
        returns.append(td["episode", "episode_return"].double())
    assert torch.equal(plain.clock, shaped.clock)  # same dynamics, same draws
    diff = returns[1] - returns[0]
    # float32 sums of ~20 (setup 1) or ~300 (stress) rewards
    assert diff.sub(const).abs().max() < (1e-4 if shaped.iterations == 1 else 2e-2)


def test_shaping_and_planning_are_validated_and_refused_where_unsupported():
    with pytest.raises(ConfigError, match="reward.shaping"):
        RewardConfig.from_cfg({"shaping": "potential"})
    with pytest.raises(ConfigError, match="obs_mode"):
        make_folder_env("high_variance", obs_mode="planning")
    with pytest.raises(ConfigError, match="shaping"):
        make_folder_env("high_variance", overrides=["reward.shaping=makespan"])
    env = make_env("high_variance", num_envs=1)
    with pytest.raises(ValueError, match="operator_means"):
        MakespanPotential(env, [0.5] * 3)
    many = Assembly.from_dict({"name": "many_common", "tasks": [
        {"id": i, "agents": ["cobot", "operator"], "cobot_time": 0.5, "operator_mean": 0.5}
        for i in range(1, 15)]})
    model = GaussianTimeModel(many, sigma=0.1)
    with pytest.raises(ConfigError, match="14 common tasks exceed max_common=12"):
        HRCSchedulingEnv(Problem(many, model, obs_mode="planning"))
    HRCSchedulingEnv(Problem(many, model))  # fine without the estimate


def test_planning_observation_width_and_estimate_from_the_true_expectation():
    cfg = compose_config(["scenario=bimodal", "env.obs_mode=planning"])
    env = make_env_from_cfg(cfg, num_envs=2, seed=0)
    ext = make_env("bimodal", num_envs=2, obs_mode="extended")
    assert env.obs_dim == ext.obs_dim + env.T + 1
    # bimodal task 14: the expectation is 0.1 min above the nominal mean, and the estimate uses it
    k = env.assembly.index_of(14)
    assert float(env.estimate.mu[k]) == pytest.approx(0.980 + 0.1, abs=0.01)


# ---- the hedged estimate (PerEnvMakespanPotential with the predictive uncertainty) -----------
def test_expected_max_is_the_normal_closed_form():
    from hrc_torchrl.sim.makespan_estimate import expected_max

    g = torch.Generator().manual_seed(0)
    x = 5.0 + 0.3 * torch.randn(400_000, generator=g, dtype=torch.float64)
    for c in (4.5, 5.0, 5.2, 6.5):
        mc = float(torch.clamp(x, min=c).mean())
        exact = float(expected_max(torch.tensor(c, dtype=torch.float64),
                                   torch.tensor(5.0, dtype=torch.float64),
                                   torch.tensor(0.09, dtype=torch.float64)))
        assert exact == pytest.approx(mc, abs=2e-3) and exact >= max(c, 5.0)
    zero = expected_max(torch.tensor([4.0, 6.0], dtype=torch.float64),
                        torch.tensor([5.0, 5.0], dtype=torch.float64), torch.zeros(2))
    assert zero.tolist() == [5.0, 6.0]  # no variance: the plain max


def _pace_env(obs_mode: str, num_envs: int = 64):
    env = make_env("shift", num_envs=num_envs, seed=2, obs_mode=obs_mode)
    td = env.reset()
    g = torch.Generator().manual_seed(1)
    for _ in range(37):  # into a folder, with some of the operator's pace observed
        mask = td["action_mask"]
        a = torch.multinomial(mask.float(), 1, generator=g).squeeze(-1)
        td = env.step(td.set("action", a))["next"]
    return env, td


def test_hedged_estimate_without_variance_is_the_certainty_equivalent_one():
    env, td = _pace_env("adaptive")
    est = env.estimate
    mu = env.pace.expected()
    est.set_means(mu)
    ce = (est(), est.candidate_left(env.state["agent"]), est.wait_left(env.state["agent"]))
    est.set_means(mu, torch.zeros_like(mu), torch.zeros(env.num_envs, dtype=torch.float64))
    hedged = (est(), est.candidate_left(env.state["agent"]), est.wait_left(env.state["agent"]))
    for a, b in zip(ce, hedged, strict=True):
        torch.testing.assert_close(a, b)
    # with the real predictive uncertainty every estimate is at least the certainty-equivalent
    est.set_means(*env.pace.predictive())
    assert bool((est.candidate_left(env.state["agent"]) >= ce[1] - 1e-9).all())
    assert bool((est() >= ce[0] - 1e-9).all()) and bool((est() > ce[0] + 1e-6).any())
    with pytest.raises(ValueError, match="both or neither"):
        est.set_means(mu, torch.zeros_like(mu))


@pytest.mark.parametrize("obs_mode", ["adaptive", "hedged"])
def test_candidate_left_on_the_valid_entries_is_the_full_one(obs_mode):
    """``candidate_left(agent, valid)`` computes only the valid entries: bit for bit the values
    of every entry computed at once, ``inf`` elsewhere, at every decision of random shifts (both
    agents, the boundaries, estimates that moved); and, certainty-equivalent with every env on
    the population's means, it is :class:`MakespanPotential`'s dense formula."""
    env = make_env("shift", num_envs=24, seed=4, obs_mode=obs_mode)
    means = env.estimate.mu.tolist()
    shared, per_env = MakespanPotential(env, means), PerEnvMakespanPotential(env, means)
    td = env.reset()
    g = torch.Generator().manual_seed(3)
    checked = 0
    while not bool(td["done"].all()):
        valid = td["action_mask"][:, 1:] & ~td["done"]
        full = env.estimate.candidate_left(env.agent)
        sparse = env.estimate.candidate_left(env.agent, valid)
        assert torch.equal(sparse[valid], full[valid]) and bool(torch.isfinite(full).all())
        assert bool(torch.isinf(sparse[~valid]).all())
        torch.testing.assert_close(per_env.candidate_left(env.agent, valid)[valid],
                                   shared.candidate_left(env.agent)[valid], rtol=0, atol=1e-9)
        checked += int(valid.sum())
        a = torch.multinomial(td["action_mask"].float(), 1, generator=g).squeeze(-1)
        td = env.step(td.set("action", a))["next"]
    assert checked > 24 * env.iterations * env.T  # several candidates per decision
    none = torch.zeros(env.num_envs, env.T, dtype=torch.bool)
    assert bool(torch.isinf(env.estimate.candidate_left(env.agent, none)).all())


def test_hedged_observation_carries_the_hedged_regret():
    """``obs_mode=hedged`` is the adaptive layout with the planning fields on the hedged
    estimate; the two layouts agree everywhere else."""
    a_env, a_td = _pace_env("adaptive", num_envs=16)
    h_env, h_td = _pace_env("hedged", num_envs=16)
    assert a_env.obs_layout == h_env.obs_layout
    planning = [a_env.obs_layout[k] for k in ("candidate_regret", "minutes_left")]
    keep = torch.ones(a_env.obs_dim, dtype=torch.bool)
    for sl in planning:
        keep[sl] = False
    torch.testing.assert_close(a_td["observation"][:, keep], h_td["observation"][:, keep])
    left = h_td["observation"][:, h_env.obs_layout["minutes_left"]].squeeze(-1)
    torch.testing.assert_close(left, h_env.estimate().float())
    assert bool((left >= a_td["observation"][:, a_env.obs_layout["minutes_left"]].squeeze(-1)
                 - 1e-4).all())
