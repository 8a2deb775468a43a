"""Operator time models (docs/model.md §2) against closed-form theory, on large seeded samples."""

from __future__ import annotations

import math

import pytest
import torch

from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import (
    BimodalTimeModel,
    GaussianTimeModel,
    LognormalTimeModel,
    OperatorTimeBank,
    make_operator_model,
)

N = 200_000
TASK14 = 13  # index of task id 14 in the default folder


def _gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _phi(x: float) -> float:
    return math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)


def _Phi(x: float) -> float:
    return 0.5 * math.erfc(-x / math.sqrt(2))


def truncnorm_moments(mu: float, sd: float, low: float) -> tuple[float, float]:
    """Mean and sd of N(mu, sd) truncated to [low, inf)."""
    a = (low - mu) / sd
    z = 1.0 - _Phi(a)
    lam = _phi(a) / z
    mean = mu + sd * lam
    var = sd * sd * (1.0 + a * lam - lam * lam)
    return mean, math.sqrt(var)


def truncnorm_cdf(x: float, mu: float, sd: float, low: float) -> float:
    a = (low - mu) / sd
    return (_Phi((x - mu) / sd) - _Phi(a)) / (1.0 - _Phi(a))


def _op_stats(asm: Assembly):
    means = torch.tensor(asm.operator_means(), dtype=torch.float64)
    op = torch.tensor(asm.operator_tasks)
    return means, op


@pytest.fixture(scope="module")
def folder(folder_assembly: Assembly) -> Assembly:
    return folder_assembly


# ---- gaussian -----------------------------------------------------------------------------------
@pytest.mark.parametrize("sigma,mode", [(0.05, "absolute"), (0.2, "absolute"),
                                        (0.05, "relative"), (0.6, "relative")])
def test_gaussian_matches_truncated_normal_theory(folder: Assembly, sigma: float,
                                                  mode: str) -> None:
    model = GaussianTimeModel(folder, sigma=sigma, sigma_mode=mode, truncate_frac=0.1)
    means, op = _op_stats(folder)
    x = model.sample((N,), _gen(1))[:, op].double()  # [N, To], contiguous below
    mu = means[op]
    sd = sigma * mu if mode == "relative" else torch.full_like(mu, sigma)
    low = 0.1 * mu
    # lower bound respected by every sample (compared at the output's float32 precision)
    assert (x.min(0).values >= low.float().double()).all()
    mean, std = x.mean(0), x.std(0)
    # a truncated distribution, not a clip: no point mass at the bound
    assert ((x <= low * (1 + 1e-6)).double().mean(0) < 1e-3).all()
    q_pts = mu + torch.tensor([-1.0, 0.0, 1.0], dtype=torch.float64)[:, None] * sd  # [3, To]
    emp_cdf = (x[None] <= q_pts[:, None]).double().mean(1)  # [3, To]
    for k in range(len(op)):
        m_k, s_k, l_k = float(mu[k]), float(sd[k]), float(low[k])
        t_mean, t_sd = truncnorm_moments(m_k, s_k, l_k)
        se = t_sd / math.sqrt(N)
        assert abs(float(mean[k]) - t_mean) < 5 * se, (k, float(mean[k]), t_mean)
        assert float(std[k]) == pytest.approx(t_sd, rel=0.015), k
        # the CDF agrees at a few quantiles (a Kolmogorov-style check)
        for j in range(3):
            xq = float(q_pts[j, k])
            if xq > l_k:
                assert float(emp_cdf[j, k]) == pytest.approx(
                    truncnorm_cdf(xq, m_k, s_k, l_k), abs=0.005), (k, j)


def test_high_variance_truncation_shifts_small_means_upward(folder: Assembly) -> None:
    """σ = 0.2 on task 13 (mean 0.294): the truncation at 0.0294 is active (P ≈ 9%) and the mean
    moves up by σ φ(α)/(1 - Φ(α)) ≈ 0.037, far beyond sampling error."""
    model = GaussianTimeModel(folder, sigma=0.2)
    x = model.sample((N,), _gen(2)).double()
    i = folder.index_of(13)
    mu, low = 0.294, 0.0294
    alpha = (low - mu) / 0.2
    shift = 0.2 * _phi(alpha) / (1 - _Phi(alpha))
    assert shift == pytest.approx(0.0367, abs=5e-4)
    got = float(x[:, i].mean())
    assert got == pytest.approx(mu + shift, abs=2.5e-3)
    assert got - mu > 0.03
    assert float(x[:, i].min()) >= 0.0294 * (1 - 1e-6)
    # large means are barely affected: task 4 (1.029), α = -4.6
    j = folder.index_of(4)
    assert float(x[:, j].mean()) == pytest.approx(1.029, abs=2.5e-3)


def test_gaussian_nan_exactly_where_operator_cannot_work(folder: Assembly) -> None:
    for model in (GaussianTimeModel(folder, sigma=0.2), LognormalTimeModel(folder),
                  BimodalTimeModel(folder, 0.05, 14, 0.1, 1.0, 0.05)):
        x = model.sample((1000,), _gen(3))
        can = torch.tensor([t.operator_ok for t in folder.tasks])
        assert torch.isnan(x[:, ~can]).all()
        assert torch.isfinite(x[:, can]).all()
        assert (x[:, can] > 0).all()


def test_sigma_zero_gives_nominal_times_exactly(folder: Assembly) -> None:
    for mode in ("absolute", "relative"):
        model = GaussianTimeModel(folder, sigma=0.0, sigma_mode=mode)
        x = model.sample((7, 3), _gen(0))
        ref = torch.tensor(folder.operator_means(), dtype=torch.float32).expand(7, 3, -1)
        assert torch.equal(torch.isnan(x), torch.isnan(ref))
        assert torch.equal(torch.nan_to_num(x), torch.nan_to_num(ref))
    assert torch.equal(torch.nan_to_num(GaussianTimeModel(folder, 0.2).expected_times()),
                       torch.nan_to_num(torch.tensor(folder.operator_means(),
                                                     dtype=torch.float32)))


# ---- bimodal ------------------------------------------------------------------------------------
def test_bimodal_mixture_on_task_14_only(folder: Assembly) -> None:
    cfg = {"kind": "bimodal", "sigma": 0.05, "mixture_task": 14, "mixture_prob": 0.1,
           "mixture_shift": 1.0, "mixture_sigma": 0.05}
    model = make_operator_model(folder, cfg)
    x = model.sample((N,), _gen(4)).double()
    means, op = _op_stats(folder)
    mu14 = float(means[TASK14])
    assert mu14 == 0.98
    col = x[:, TASK14]
    slow = col > mu14 + 0.5
    frac = float(slow.double().mean())
    assert frac == pytest.approx(0.1, abs=5 * math.sqrt(0.09 / N))
    # each component ~ N(mean, 0.05) and N(mean + 1, 0.05)
    assert float(col[~slow].mean()) == pytest.approx(mu14, abs=1e-3)
    assert float(col[~slow].std()) == pytest.approx(0.05, rel=0.02)
    assert float(col[slow].mean()) == pytest.approx(mu14 + 1.0, abs=2e-3)
    assert float(col[slow].std()) == pytest.approx(0.05, rel=0.03)
    assert float(col.mean()) == pytest.approx(mu14 + 0.1, abs=3e-3)
    # every other operator task is plain N(mean, 0.05)
    others = [i for i in op.tolist() if i != TASK14]
    xo = x[:, others].contiguous()
    mo = means[others]
    assert torch.allclose(xo.mean(0), mo, atol=5 * 0.05 / math.sqrt(N), rtol=0)
    assert torch.allclose(xo.std(0), torch.full_like(mo, 0.05), rtol=0.015, atol=0)
    assert not (xo > mo + 0.5).any()


def test_bimodal_mixture_task_is_configurable(folder: Assembly) -> None:
    model = BimodalTimeModel(folder, 0.05, mixture_task=8, mixture_prob=0.5,
                             mixture_shift=2.0, mixture_sigma=0.01)
    x = model.sample((20_000,), _gen(5)).double()
    i8 = folder.index_of(8)
    assert float((x[:, i8] > 0.997 + 1.0).double().mean()) == pytest.approx(0.5, abs=0.02)
    assert float((x[:, TASK14] > 0.98 + 0.5).double().mean()) == 0.0
    none = BimodalTimeModel(folder, 0.05, 14, 0.0, 1.0, 0.05).sample((20_000,), _gen(5))
    assert float(none[:, TASK14].max()) < 0.98 + 0.5
    always = BimodalTimeModel(folder, 0.05, 14, 1.0, 1.0, 0.05).sample((20_000,), _gen(5))
    assert float(always[:, TASK14].min()) > 0.98 + 0.5


# ---- lognormal ----------------------------------------------------------------------------------
def test_lognormal_matches_measured_mean_and_sd(folder: Assembly) -> None:
    model = make_operator_model(folder, {"kind": "lognormal"})
    assert isinstance(model, LognormalTimeModel)
    op = list(folder.operator_tasks)
    x = model.sample((N,), _gen(6))[:, op].double()
    assert (x > 0).all()
    mean, std, log_std = x.mean(0), x.std(0), x.log().std(0)
    for k, i in enumerate(op):
        t = folder.tasks[i]
        sd = 0.1 if t.id == 12 else t.operator_sd
        assert float(mean[k]) == pytest.approx(t.operator_mean, abs=5 * sd / math.sqrt(N)), t.id
        assert float(std[k]) == pytest.approx(sd, rel=0.02), t.id
        # log-times are normal with sd sqrt(log(1 + cv^2))
        assert float(log_std[k]) == pytest.approx(
            math.sqrt(math.log1p((sd / t.operator_mean) ** 2)), rel=0.02), t.id


# ---- reproducibility, shapes ----------------------------------------------------------------------
MODELS = {
    "gaussian": {"kind": "gaussian", "sigma": 0.2},
    "relative": {"kind": "gaussian", "sigma": 0.2, "sigma_mode": "relative"},
    "bimodal": {"kind": "bimodal", "sigma": 0.05, "mixture_task": 14, "mixture_prob": 0.1,
                "mixture_shift": 1.0, "mixture_sigma": 0.05},
    "lognormal": {"kind": "lognormal"},
}


@pytest.mark.parametrize("name", list(MODELS))
def test_same_seed_same_samples(folder: Assembly, name: str) -> None:
    model = make_operator_model(folder, MODELS[name])
    a = model.sample((64, 3), _gen(11))
    b = model.sample((64, 3), _gen(11))
    c = model.sample((64, 3), _gen(12))
    op = list(folder.operator_tasks)
    assert torch.equal(a[..., op], b[..., op])
    assert not torch.equal(a[..., op], c[..., op])
    # successive draws from one generator differ
    g = _gen(11)
    assert not torch.equal(model.sample((64, 3), g)[..., op], model.sample((64, 3), g)[..., op])


@pytest.mark.parametrize("name", list(MODELS))
@pytest.mark.parametrize("shape", [(), (5,), (4, 15)])
def test_output_shape_dtype_device(folder: Assembly, name: str, shape: tuple) -> None:
    model = make_operator_model(folder, MODELS[name])
    x = model.sample(shape, _gen(0))
    assert x.shape == (*shape, folder.num_tasks)
    assert x.dtype == torch.float32
    assert x.device == torch.device("cpu")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("name", list(MODELS))
def test_output_on_cuda(folder: Assembly, name: str) -> None:
    model = make_operator_model(folder, MODELS[name], device="cuda")
    g = torch.Generator(device="cuda").manual_seed(0)
    x = model.sample((1000, 2), g)
    assert x.device.type == "cuda" and x.dtype == torch.float32
    can = torch.tensor([t.operator_ok for t in folder.tasks], device="cuda")
    assert torch.isnan(x[..., ~can]).all() and torch.isfinite(x[..., can]).all()


# ---- time bank ----------------------------------------------------------------------------------
def test_time_bank_replays_then_raises(folder: Assembly) -> None:
    times = GaussianTimeModel(folder, 0.2).sample((5, 2), _gen(7))
    bank = OperatorTimeBank(folder, times)
    a = bank.sample((2, 2), None)
    b = bank.sample((3, 2), None)
    assert torch.equal(torch.nan_to_num(a), torch.nan_to_num(times[:2]))
    assert torch.equal(torch.nan_to_num(b), torch.nan_to_num(times[2:]))
    assert a.dtype == torch.float32 and a.shape == (2, 2, folder.num_tasks)
    with pytest.raises(ValueError, match="exhausted"):
        bank.sample((1, 2), None)
    bank2 = OperatorTimeBank(folder, times)
    with pytest.raises(ValueError, match="iterations"):
        bank2.sample((1, 3), None)
    with pytest.raises(ValueError, match="exhausted"):
        bank2.sample((6, 2), None)
    assert torch.equal(torch.nan_to_num(bank2.sample((5, 2), None)), torch.nan_to_num(times))


def test_time_bank_rejects_wrong_shape(folder: Assembly) -> None:
    with pytest.raises(ValueError, match="shape"):
        OperatorTimeBank(folder, torch.zeros(4, folder.num_tasks))
    with pytest.raises(ValueError, match="shape"):
        OperatorTimeBank(folder, torch.zeros(4, 1, folder.num_tasks + 1))


@pytest.mark.parametrize("bad", [math.nan, -0.5])
def test_time_bank_rejects_invalid_times(folder: Assembly, bad: float) -> None:
    from hrc_torchrl.sim import HRCSchedulingEnv

    times = GaussianTimeModel(folder, 0.05).sample((2, 1), _gen(8))
    times[1, 0, folder.index_of(4)] = bad  # task 4: operator only
    with pytest.raises(ValueError, match="4|time"):
        env = HRCSchedulingEnv(folder, OperatorTimeBank(folder, times), num_envs=2, seed=0)
        env.reset()  # never stepped: stepping would hang on NaN
