"""Operator time models (docs/model.md §2) against closed-form theory, on large seeded samples."""

from __future__ import annotations

import math

import pytest
import torch

from hrc_torchrl.errors import ConfigError
from hrc_torchrl.problem.assembly import Assembly
from hrc_torchrl.problem.operator_models import (
    BimodalTimeModel,
    GaussianTimeModel,
    LognormalTimeModel,
    OperatorTimeBank,
    PopulationTimeModel,
    expected_durations,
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
    "population": {"kind": "population"},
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
    from hrc_torchrl.problem.problem import Problem
    from hrc_torchrl.sim import HRCSchedulingEnv

    times = GaussianTimeModel(folder, 0.05).sample((2, 1), _gen(8))
    times[1, 0, folder.index_of(4)] = bad  # task 4: operator only
    with pytest.raises(ValueError, match="4|time"):
        env = HRCSchedulingEnv(Problem(folder, OperatorTimeBank(folder, times)), num_envs=2, seed=0)
        env.reset()  # never stepped: stepping would hang on NaN


# ---- population ---------------------------------------------------------------------------------
POP = {"kind": "population"}
POP_NO_LEARNING = {"kind": "population", "learning_slope": 0.0}


def _log_residual(model, x: torch.Tensor) -> torch.Tensor:
    """log d - (log m_k - s_k^2/2): the sum of the random effects, [..., K]."""
    op = list(model.assembly.operator_tasks)
    return x[..., op].double().log() - model._mu


def test_population_mean_matches_expected_times_and_nominal(folder: Assembly) -> None:
    """E[d] = m_k exp((sd_o^2 + sd_f^2)/2) E[exp L(f)]; with no effects and no learning E[d] is
    the nominal mean exactly (m_k is the mean, not the median)."""
    op = list(folder.operator_tasks)
    nominal = torch.tensor(folder.operator_means(), dtype=torch.float64)[op]
    flat = make_operator_model(folder, {**POP_NO_LEARNING, "sd_operator": 0.0, "sd_folder": 0.0,
                                        "sd_operator_task": 0.0})
    x = flat.sample((N,), _gen(20))[:, op].double()
    # se of the mean of a lognormal with log-sd 0.12: about 0.12 m / sqrt(N)
    assert torch.allclose(x.mean(0), nominal, rtol=5 * 0.121 / math.sqrt(N), atol=0)
    assert torch.allclose(flat.expected_times()[op].double(), nominal, rtol=1e-6)
    model = make_operator_model(folder, POP)
    x = model.sample((N,), _gen(21))[:, op].double()
    expected = model.expected_times()[op].double()
    factor = math.exp((0.1 ** 2 + 0.08 ** 2 + 0.05 ** 2) / 2) * model.mean_learning_factor(0)
    assert torch.allclose(expected, nominal * factor, rtol=1e-6)
    sd_total = math.sqrt(0.1 ** 2 + 0.08 ** 2 + 0.05 ** 2 + 0.12 ** 2 + 0.05 ** 2)  # + learning
    assert torch.allclose(x.mean(0), expected, rtol=5 * sd_total / math.sqrt(N), atol=0)
    # what the dispatch rules and the makespan estimate use agrees (20 000 draws of its own)
    mc = torch.tensor(expected_durations(model), dtype=torch.float64)[op]
    assert torch.allclose(mc, expected, rtol=5 * sd_total / math.sqrt(20_000), atol=0)
    # the closed-form learning factor against a quadrature over f ~ U[0, 20]
    f = torch.linspace(0, 20, 200_001, dtype=torch.float64)
    assert model.mean_learning_factor(3) == pytest.approx(
        float(model.learning(f + 3).exp().mean()), rel=1e-6)


def test_population_variance_components_and_within_folder_correlation(folder: Assembly) -> None:
    """Log-residuals: var = sd_o^2 + sd_f^2 + sd_ot^2 + s^2; cov(two tasks, same folder) =
    sd_o^2 + sd_f^2; cov(same task, two folders of one operator) = sd_o^2 + sd_ot^2. Tolerances
    ~5 standard errors."""
    model = make_operator_model(folder, POP_NO_LEARNING)
    r = _log_residual(model, model.sample((20_000, 4), _gen(22)))  # [E, I, K]
    so2, sf2, sw2, s2 = 0.1 ** 2, 0.08 ** 2, 0.05 ** 2, 0.12 ** 2
    assert float(r.var()) == pytest.approx(so2 + sf2 + sw2 + s2, rel=0.02)
    a, b = r[:, :, 0].flatten(), r[:, :, 3].flatten()  # tasks 1 and 4, same folder
    assert float(torch.cov(torch.stack([a, b]))[0, 1]) == pytest.approx(so2 + sf2, abs=0.0012)
    corr = float(torch.corrcoef(torch.stack([a, b]))[0, 1])
    assert corr == pytest.approx(model.within_folder_correlation(), abs=0.02)
    assert model.within_folder_correlation() == pytest.approx(0.4925, abs=1e-4)
    assert model.within_folder_correlation(same_operator=True) == pytest.approx(0.3077, abs=1e-4)
    c0, c1 = r[:, 0, 0], r[:, 1, 0]  # task 1 in folders 0 and 1 of the same operator
    assert float(torch.cov(torch.stack([c0, c1]))[0, 1]) == pytest.approx(so2 + sw2, abs=0.0015)
    # the components one by one: operator means, folder means within an operator, task noise
    folder_mean = r.mean(-1)  # [E, I]: u + v + mean z s
    within = r - folder_mean[..., None]
    k = r.shape[-1]
    assert float(within.var()) == pytest.approx((sw2 + s2) * (k - 1) / k, rel=0.02)
    op_mean = folder_mean.mean(1)  # u + mean w + mean v + ...
    assert float(op_mean.var()) == pytest.approx(so2 + sw2 / k + sf2 / 4 + s2 / (4 * k),
                                                 rel=0.05)
    # the operator's profile: the same task in two of its folders, net of the folder levels
    p0, p1 = within[:, 0, 0], within[:, 1, 0]
    assert float(torch.cov(torch.stack([p0, p1]))[0, 1]) == pytest.approx(sw2 * (k - 1) / k,
                                                                          abs=0.0008)


def test_population_learning_curve_and_slope(folder: Assembly) -> None:
    """No operator/folder effects, experience 0: mean log-time follows L(i) = log(floor +
    (1 - floor) exp(-rate i)), whose slope at 0 is learning_slope (-0.01 per folder)."""
    model = make_operator_model(folder, {**POP, "sd_operator": 0.0, "sd_folder": 0.0,
                                         "experience": [0, 0]})
    assert model.rate == pytest.approx(0.04)
    r = _log_residual(model, model.sample((5000, 40), _gen(23)))  # [E, I, K]
    curve = r.mean((0, 2))  # [I]
    i = torch.arange(40, dtype=torch.float64)
    se = 0.13 / math.sqrt(5000 * r.shape[-1])
    assert torch.allclose(curve, model.learning(i), atol=5 * se)
    assert float(model.learning(torch.tensor(1e-6))) / 1e-6 == pytest.approx(-0.01, rel=1e-4)
    assert float(model.learning(torch.tensor(1e6))) == pytest.approx(math.log(0.75))
    # least-squares slope of the mean log-time over the first 5 folders: about 1 % per folder
    i5, c5 = i[:5] - i[:5].mean(), curve[:5] - curve[:5].mean()
    slope = float((i5 * c5).sum() / (i5 ** 2).sum())
    assert slope == pytest.approx(-0.0097, abs=0.001)


def test_population_experience_drawn_per_episode(folder: Assembly) -> None:
    """With no noise at all, d[e, i] = m exp(L(f_e + i)): one f_e per row, uniform on the range,
    shared by the row's folders."""
    model = make_operator_model(folder, {**POP, "sd_operator": 0.0, "sd_folder": 0.0,
                                         "sd_operator_task": 0.0, "task_log_sd": 0.0,
                                         "experience": [5, 15]})
    r = _log_residual(model, model.sample((4000, 3), _gen(24)))
    assert torch.allclose(r, r[..., :1].expand_as(r), atol=1e-6)  # one level per folder
    # invert L: f + i = -log((exp(r) - floor) / (1 - floor)) / rate
    n = -torch.log((r[..., 0].exp() - 0.75) / 0.25) / model.rate  # [E, I]
    assert torch.allclose(n[:, 1] - n[:, 0], torch.ones(4000, dtype=torch.float64), atol=1e-3)
    f = n[:, 0]
    assert float(f.min()) >= 5 - 1e-3 and float(f.max()) <= 15 + 1e-3
    assert float(f.mean()) == pytest.approx(10, abs=0.2)
    assert float(f.std()) == pytest.approx(10 / math.sqrt(12), rel=0.05)


def test_population_operator_effect_shared_by_an_episode_row(folder: Assembly) -> None:
    """Only the operator effect: every folder and task of a row shares u_e; rows differ."""
    model = make_operator_model(folder, {**POP_NO_LEARNING, "sd_folder": 0.0, "task_log_sd": 0.0,
                                         "sd_operator_task": 0.0})
    r = _log_residual(model, model.sample((2000, 5), _gen(25)))
    assert torch.allclose(r, r[:, :1, :1].expand_as(r), atol=1e-6)
    assert float(r[:, 0, 0].std()) == pytest.approx(0.1, rel=0.05)


def test_population_per_task_parameters(folder: Assembly) -> None:
    cfg = {**POP_NO_LEARNING, "sd_operator": 0.0, "sd_folder": 0.0, "sd_operator_task": 0.0,
           "task_means": {4: 2.0, "8": 0.5}, "task_log_sd": {4: 0.3}}
    model = make_operator_model(folder, cfg)
    x = model.sample((N,), _gen(26)).double()
    i4, i8, i1 = folder.index_of(4), folder.index_of(8), folder.index_of(1)
    assert float(x[:, i4].mean()) == pytest.approx(2.0, rel=5 * 0.31 / math.sqrt(N))
    assert float(x[:, i4].log().std()) == pytest.approx(0.3, rel=0.01)
    assert float(x[:, i8].mean()) == pytest.approx(0.5, rel=5 * 0.12 / math.sqrt(N))
    assert float(x[:, i1].log().std()) == pytest.approx(0.12, rel=0.01)
    again = make_operator_model(folder, model.to_cfg())
    assert torch.equal(again.sample((50, 2), _gen(1)).nan_to_num(),
                       model.sample((50, 2), _gen(1)).nan_to_num())


def test_population_common_random_numbers_across_parameters(folder: Assembly) -> None:
    """The generator is consumed identically whatever the parameters: a larger operator sd
    moves the same draws further (monotone in each element)."""
    a = make_operator_model(folder, {**POP, "sd_operator": 0.05}).sample((100, 3), _gen(27))
    b = make_operator_model(folder, {**POP, "sd_operator": 0.20}).sample((100, 3), _gen(27))
    op = list(folder.operator_tasks)
    ratio = (b[..., op] / a[..., op]).log()  # = 3 u_small (the same u draw, scaled)
    assert torch.allclose(ratio, ratio[:, :1, :1].expand_as(ratio), atol=1e-5)


def test_population_interruptions_add_exponential_minutes(folder: Assembly) -> None:
    """Interruptions are drawn after everything else, so the same generator gives the same
    log-normal part: the difference to the model without them is 0 or an interruption, on a
    share ``interruption_rate`` of the executions, of mean ``interruption_minutes``
    (exponential: sd = mean); ``expected_times`` adds ``rate x minutes``."""
    rate, minutes = 0.05, 0.8
    plain = make_operator_model(folder, POP)
    hit = make_operator_model(folder, {**POP, "interruption_rate": rate,
                                       "interruption_minutes": minutes})
    op = list(folder.operator_tasks)
    a = plain.sample((4000, 5), _gen(31))[..., op].double()
    b = hit.sample((4000, 5), _gen(31))[..., op].double()
    extra = b - a
    assert float(extra.min()) > -1e-5  # float32 rounding only
    on = extra > 1e-5
    n = on.numel()
    share = float(on.double().mean())
    assert abs(share - rate) < 5 * math.sqrt(rate * (1 - rate) / n)
    x = extra[on]
    assert abs(float(x.mean()) - minutes) < 5 * minutes / math.sqrt(x.numel())
    assert abs(float(x.std()) - minutes) < 0.1 * minutes
    assert float(extra.var()) == pytest.approx(hit.interruption_variance(), rel=0.1)
    want = plain.expected_times()[op].double() + rate * minutes
    assert torch.allclose(hit.expected_times()[op].double(), want, rtol=1e-6)
    assert hit.to_cfg()["interruption_rate"] == rate
    assert make_operator_model(folder, hit.to_cfg()).interruption_minutes == minutes


def test_population_refuses_more_than_two_batch_dims(folder: Assembly) -> None:
    with pytest.raises(ValueError, match="episodes"):
        make_operator_model(folder, POP).sample((2, 3, 4), _gen(0))


@pytest.mark.parametrize("cfg,key,value", [
    ({"sd_operator": -0.1}, "scenario.operator_model.sd_operator", "-0.1"),
    ({"sd_operator_task": -0.05}, "scenario.operator_model.sd_operator_task", "-0.05"),
    ({"sd_operator": "0.1"}, "scenario.operator_model.sd_operator", "'0.1'"),
    ({"sd_folder": math.inf}, "scenario.operator_model.sd_folder", "inf"),
    ({"sd_folder": 5.0}, "scenario.operator_model.sd_folder", "5.0"),
    ({"task_log_sd": -0.13}, "scenario.operator_model.task_log_sd", "-0.13"),
    ({"task_log_sd": {4: math.nan}}, "scenario.operator_model.task_log_sd.4", "nan"),
    ({"task_log_sd": {11: 0.1}}, "scenario.operator_model.task_log_sd.11", "cannot do task 11"),
    ({"task_means": {99: 0.5}}, "scenario.operator_model.task_means", "99"),
    ({"task_means": {4: 0.0}}, "scenario.operator_model.task_means.4", "0.0"),
    ({"task_means": [0.5]}, "scenario.operator_model.task_means", "[0.5]"),
    ({"learning_slope": 0.01}, "scenario.operator_model.learning_slope", "0.01"),
    ({"learning_slope": -0.9}, "scenario.operator_model.learning_slope", "-0.9"),
    ({"learning_floor": 0.0}, "scenario.operator_model.learning_floor", "0.0"),
    ({"learning_floor": 1.0}, "scenario.operator_model.learning_floor", "< 1"),
    ({"learning_floor": 1.5}, "scenario.operator_model.learning_floor", "1.5"),
    ({"experience": [10, 5]}, "scenario.operator_model.experience", "low <= high"),
    ({"experience": 3}, "scenario.operator_model.experience", "3"),
    ({"experience": [-1, 5]}, "scenario.operator_model.experience[0]", "-1"),
    ({"fatigue": -0.5}, "scenario.operator_model.fatigue", "-0.5"),
    ({"interruption_rate": -0.01}, "scenario.operator_model.interruption_rate", "-0.01"),
    ({"interruption_rate": 0.9}, "scenario.operator_model.interruption_rate", "0.9"),
    ({"interruption_minutes": 0.0}, "scenario.operator_model.interruption_minutes", "0.0"),
    ({"sigma": 0.2}, "scenario.operator_model", "sigma"),
])
def test_population_bad_parameters_refused(folder: Assembly, cfg: dict, key: str,
                                           value: str) -> None:
    with pytest.raises(ConfigError) as info:
        make_operator_model(folder, {**POP, **cfg})
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(key + ":") and value in msg, msg


def test_population_nan_layout_and_positive_times(folder: Assembly) -> None:
    x = make_operator_model(folder, POP).sample((300, 4), _gen(28))
    can = torch.tensor([t.operator_ok for t in folder.tasks])
    assert torch.isnan(x[..., ~can]).all()
    assert torch.isfinite(x[..., can]).all() and (x[..., can] > 0).all()


def test_population_scenarios_compose(folder: Assembly) -> None:
    """scenario=population / shift take the population group's block; another block is one
    override away; the batched env draws [n, iterations, T] from it."""
    from hrc_torchrl.config import compose_config, make_env_from_cfg, problem_from_cfg

    p = problem_from_cfg(compose_config(["scenario=population"]))
    assert isinstance(p.operator_model, PopulationTimeModel) and p.iterations == 1
    assert p.operator_model.sd_operator == 0.1
    p = problem_from_cfg(compose_config(
        ["scenario=population", "population@scenario.operator_model=fitted_synthetic"]))
    assert p.operator_model.sd_operator != 0.1 and p.operator_model.experience == (0.0, 20.0)
    env = make_env_from_cfg(compose_config(["scenario=shift"]), num_envs=3)
    env.reset()
    assert env.op_times.shape == (3, 10, folder.num_tasks)
    assert torch.equal(torch.isnan(env.op_times[0, 0]),
                       torch.tensor([not t.operator_ok for t in folder.tasks]))


def test_population_defaults_and_fatigue_carried(folder: Assembly) -> None:
    model = make_operator_model(folder, {**POP, "fatigue": 0.5, "learning_slope": 0.0,
                                         "learning_floor": 1.0})
    assert isinstance(model, PopulationTimeModel)
    assert model.fatigue == 0.5 and model.rate == 0.0
    d = make_operator_model(folder, POP)
    assert (d.sd_operator, d.sd_folder, d.sd_operator_task, d.learning_slope, d.learning_floor,
            d.experience, d.fatigue) == (0.1, 0.08, 0.05, -0.01, 0.75, (0.0, 20.0), 0.0)
    assert torch.allclose(d.task_log_sd, torch.full_like(d.task_log_sd, 0.12))
