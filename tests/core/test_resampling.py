import math

import pytest
import torch
from diffusers import (
    CogVideoXDDIMScheduler,
    CogVideoXDPMScheduler,
    DDIMScheduler,
    DDPMScheduler,
    DPMSolverMultistepScheduler,
    DPMSolverSinglestepScheduler,
    EulerAncestralDiscreteScheduler,
    EulerDiscreteScheduler,
    FlowMatchEulerDiscreteScheduler,
    HeunDiscreteScheduler,
    LMSDiscreteScheduler,
    PNDMScheduler,
    UniPCMultistepScheduler,
)
from helpers import ALL_SUPPORTED, FLOW_SCHEDULERS, gaussian_denoiser, make_scheduler, unipc_flow

from cdgs_gen import ResamplingScheduler, SearchHooks, convert_model_output, resample_count, supported_scheduler_names


@pytest.mark.parametrize(
    "cls",
    [
        PNDMScheduler,
        HeunDiscreteScheduler,
        LMSDiscreteScheduler,
        DPMSolverSinglestepScheduler,
    ],
)
def test_unsupported_schedulers_are_refused_with_the_supported_list(cls):
    scheduler = cls()
    scheduler.set_timesteps(10)
    with pytest.raises(ValueError) as info:
        ResamplingScheduler(scheduler)
    message = str(info.value)
    assert cls.__name__ in message
    for name in supported_scheduler_names():
        assert name in message


def test_scheduler_without_timesteps_and_negative_eta_are_refused():
    with pytest.raises(ValueError, match="set_timesteps"):
        ResamplingScheduler(DDIMScheduler())
    with pytest.raises(ValueError, match="eta"):
        ResamplingScheduler(make_scheduler(DDIMScheduler)).check_eta(-0.5)


@pytest.mark.parametrize(
    "cls,honours",
    [
        (DDIMScheduler, True),
        (CogVideoXDPMScheduler, True),
        (CogVideoXDDIMScheduler, False),
        (DDPMScheduler, False),
        (EulerDiscreteScheduler, False),
        (EulerAncestralDiscreteScheduler, False),
        (DPMSolverMultistepScheduler, False),
        (FlowMatchEulerDiscreteScheduler, False),
        (unipc_flow, False),
    ],
)
def test_eta_is_refused_where_the_step_would_ignore_it(cls, honours):
    wrapped = ResamplingScheduler(make_scheduler(cls))
    wrapped.check_eta(0.0)  # always allowed
    if honours:
        wrapped.check_eta(0.5)
    else:
        name = type(wrapped.scheduler).__name__
        with pytest.raises(ValueError, match=f"`eta` 0.5 has no effect with {name}"):
            wrapped.check_eta(0.5)


def test_config_eta_is_the_eta_the_step_uses(quiet):
    """One source of truth: CDGSConfig.eta reaches the scheduler step (eta=1 on DDIM differs from eta=0, and equals
    diffusers' own eta=1 DDIM loop with the same generator)."""
    from cdgs_gen import CDGSConfig, WindowCompositor, guided_search, plan_windows

    def run(eta):
        scheduler = make_scheduler(DDIMScheduler, steps=6)
        x = torch.ones(1, 4) * scheduler.init_noise_sigma
        config = CDGSConfig(method="multidiffusion", num_candidates=1, eta=eta)
        denoiser = lambda w, t, rows: 0.5 * w  # noqa: E731
        return guided_search(
            denoiser,
            x,
            ResamplingScheduler(scheduler),
            WindowCompositor({1: plan_windows(4, 4, 4)}),
            config,
            generator=torch.Generator().manual_seed(3),
            hooks=SearchHooks(progress_bar=quiet),
        ).latents

    plain = make_scheduler(DDIMScheduler, steps=6)
    gen, x = torch.Generator().manual_seed(3), torch.ones(1, 4) * plain.init_noise_sigma
    for t in plain.timesteps:
        x = plain.step(0.5 * x, t, x, eta=1.0, generator=gen).prev_sample
    assert torch.equal(run(1.0), x)
    assert not torch.allclose(run(0.0), x)


def test_paper_resample_schedule_grows_to_u_t():
    counts = [resample_count("paper", i, 50, 10) for i in range(50)]
    assert counts[0] == 1 and counts[-1] == 10
    assert counts == sorted(counts)
    assert counts[24] == math.ceil(25 / 50 * 10)  # (T - t + 1) / T * U_T at t = 26
    assert resample_count("constant", 3, 50, 7) == 7
    assert resample_count(lambda i, n: 1 + i % 2, 3, 50, 7) == 2
    with pytest.raises(ValueError, match="resample"):
        resample_count("linear", 0, 50, 10)
    with pytest.raises(ValueError, match="int >= 1"):
        resample_count(lambda i, n: 0, 0, 50, 10)


@pytest.mark.parametrize("cls", ALL_SUPPORTED)
def test_renoise_restores_the_marginal_variance(cls):
    """x_{i+1} drawn exactly from q for N(0, s^2) data; renoise must give x_i with q's moments at level i."""
    scheduler = make_scheduler(cls, steps=10)
    rs = ResamplingScheduler(scheduler)
    s2, n = 0.25, 200_000
    gen = torch.Generator().manual_seed(0)
    x0 = torch.randn(n, 1, generator=gen, dtype=torch.float64) * math.sqrt(s2)
    for i in (2, 6, 9):
        ad = rs.adapter
        a_to, scale_to = float(ad.abar_to[i]), float(ad.scale_to[i])
        x_next = math.sqrt(a_to) * x0 + math.sqrt(1 - a_to) * torch.randn(n, 1, generator=gen, dtype=torch.float64)
        x_next = x_next * scale_to
        back = rs.renoise(x_next, i, gen)
        a_at, scale_at = float(ad.abar_at[i]), float(ad.scale_at[i])
        expected_var = (a_at * s2 + 1 - a_at) * scale_at**2
        rel = back.var().item() / expected_var
        assert abs(rel - 1) < 0.02, (i, rel)
        # the renoised sample keeps its correlation with the clean data: cov = sqrt(abar) s^2 * scale
        cov = ((back - back.mean()) * x0).mean().item()
        standard_error = math.sqrt(back.var().item() * s2 / n)
        assert abs(cov - math.sqrt(a_at) * s2 * scale_at) < 5 * standard_error


def test_renoise_is_one_draw_of_the_exact_kernel():
    rs = ResamplingScheduler(make_scheduler(DDIMScheduler, steps=10))
    x = torch.randn(4, 3)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    out = rs.renoise(x, 3, g1)
    r = float(rs.adapter.abar_at[3] / rs.adapter.abar_to[3])
    z = torch.randn(x.shape, generator=g2)
    assert torch.allclose(out, math.sqrt(r) * x + math.sqrt(1 - r) * z, atol=1e-6)


@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
def test_model_output_conversion_recovers_x0_and_eps(prediction_type):
    abar = 0.37
    x0, eps = torch.randn(5), torch.randn(5)
    x = math.sqrt(abar) * x0 + math.sqrt(1 - abar) * eps
    out = {"epsilon": eps, "sample": x0, "v_prediction": math.sqrt(abar) * eps - math.sqrt(1 - abar) * x0}[
        prediction_type
    ]
    got_x0, got_eps = convert_model_output(out, x, abar, prediction_type)
    assert torch.allclose(got_x0, x0, atol=1e-5) and torch.allclose(got_eps, eps, atol=1e-5)


def test_euler_levels_are_read_from_its_sigmas():
    scheduler = make_scheduler(EulerDiscreteScheduler, steps=8, use_karras_sigmas=True)
    rs = ResamplingScheduler(scheduler)
    sig = scheduler.sigmas.double()
    assert torch.allclose(rs.adapter.abar_at, 1 / (1 + sig[:8] ** 2))
    assert torch.allclose(rs.adapter.scale_at, (1 + sig[:8] ** 2).sqrt())


def test_multistep_history_is_reset_and_reindexed():
    scheduler = make_scheduler(DPMSolverMultistepScheduler, steps=10)
    rs = ResamplingScheduler(scheduler)
    x = torch.randn(3, 4)
    for i in range(2):
        x = rs.step(torch.randn(3, 4), i, x)
    assert scheduler.lower_order_nums > 0
    last = scheduler.model_outputs[-1].clone()
    rs.remap(lambda history: history[torch.tensor([2, 2, 0])])
    assert torch.equal(scheduler.model_outputs[-1], last[[2, 2, 0]])
    rs.reset_history()
    assert scheduler.lower_order_nums == 0 and all(m is None for m in scheduler.model_outputs)


def test_resampling_steps_the_same_level_again_for_stateful_schedulers():
    # Euler keeps a step index; the wrapper must step level i again after a jump, not level i + 1.
    s1, s2 = make_scheduler(EulerDiscreteScheduler, steps=10), make_scheduler(EulerDiscreteScheduler, steps=10)
    r1, r2 = ResamplingScheduler(s1), ResamplingScheduler(s2)
    x, out = torch.randn(2, 3), torch.randn(2, 3)
    once = r1.step(out, 4, x)
    r2.step(out, 4, x)
    twice = r2.step(out, 4, x)
    assert torch.equal(once, twice)


# -- flow matching ---------------------------------------------------------------------------------------------------


def _flow_levels(rs, i):
    """(s at level i, s where step i lands) read from the scheduler's own sigmas."""
    sig = rs.scheduler.sigmas.double()
    return float(sig[i]), float(sig[i + 1])


def test_mismatched_flow_configurations_are_refused():
    with pytest.raises(ValueError, match="use_flow_sigmas=True together with prediction_type='flow_prediction'"):
        ResamplingScheduler(make_scheduler(UniPCMultistepScheduler, prediction_type="flow_prediction"))
    with pytest.raises(ValueError, match="use_flow_sigmas=True together"):
        ResamplingScheduler(make_scheduler(UniPCMultistepScheduler, use_flow_sigmas=True))
    with pytest.raises(ValueError, match="invert_sigmas"):
        ResamplingScheduler(make_scheduler(FlowMatchEulerDiscreteScheduler, invert_sigmas=True))


@pytest.mark.parametrize("cls", FLOW_SCHEDULERS)
def test_flow_levels_are_read_from_the_sigmas(cls):
    rs = ResamplingScheduler(make_scheduler(cls, steps=12))
    assert rs.flow and rs.prediction_type == "flow_prediction"
    for i in (0, 5, 11):
        s, s_next = _flow_levels(rs, i)
        assert rs.sigma(i) == pytest.approx(s, abs=1e-12)
        k = math.hypot(1 - s, s)
        assert rs.abar(i) == pytest.approx((1 - s) ** 2 / k**2, abs=1e-12)
        assert float(rs.adapter.scale_at[i]) == pytest.approx(k, abs=1e-12)
        assert float(rs.adapter.abar_to[i]) == pytest.approx((1 - s_next) ** 2 / ((1 - s_next) ** 2 + s_next**2))
    assert float(rs.adapter.abar_to[-1]) == 1.0  # the terminal level is clean


def test_dynamic_shift_levels_follow_the_mu_the_pipeline_passes():
    low, high = (make_scheduler(FlowMatchEulerDiscreteScheduler, steps=1) for _ in range(2))
    for scheduler, mu in ((low, 0.5), (high, 1.15)):
        scheduler.register_to_config(use_dynamic_shifting=True)
        scheduler.set_timesteps(8, mu=mu)
    r_low, r_high = ResamplingScheduler(low), ResamplingScheduler(high)
    # a longer sequence (larger mu) spends more steps at high noise: every interior level is noisier
    assert all(r_high.sigma(i) > r_low.sigma(i) for i in range(1, 8))
    t = 1 - 4 * (1 - 1 / 1000) / 7  # the unshifted level of step 4 of 8 (linspace from 1 to 1 / 1000)
    # FLUX's exponential time shift: exp(mu) / (exp(mu) + (1 / t - 1))
    assert r_high.sigma(4) == pytest.approx(math.exp(1.15) / (math.exp(1.15) + (1 / t - 1)), abs=1e-6)


@pytest.mark.parametrize("cls", FLOW_SCHEDULERS)
def test_flow_renoise_is_one_draw_of_the_flow_kernel(cls):
    """x_s' = a x_s + b z with a = (1 - s') / (1 - s), b^2 = s'^2 - a^2 s^2 (the exact forward kernel of the flow)."""
    rs = ResamplingScheduler(make_scheduler(cls, steps=10))
    x = torch.randn(4, 3, dtype=torch.float64)
    for i in (0, 3, 9):
        s_noisy, s = _flow_levels(rs, i)
        out = rs.renoise(x, i, torch.Generator().manual_seed(5))
        z = torch.randn(x.shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
        a = (1 - s_noisy) / (1 - s)
        b = math.sqrt(max(s_noisy**2 - a**2 * s**2, 0.0))
        assert torch.allclose(out, a * x + b * z, atol=1e-10), i


@pytest.mark.parametrize("cls", FLOW_SCHEDULERS)
def test_flow_add_noise_is_the_flow_interpolation(cls):
    rs = ResamplingScheduler(make_scheduler(cls, steps=10))
    clean = torch.randn(3, 5, dtype=torch.float64)
    for level in (0, 4, 10):
        s = float(rs.scheduler.sigmas[level])
        out = rs.add_noise(clean, level, torch.Generator().manual_seed(2))
        z = torch.randn(clean.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
        assert torch.allclose(out, (1 - s) * clean + s * z, atol=1e-10), level


def test_flow_velocity_conversion_recovers_x0_and_eps_and_inverts():
    from cdgs_gen.resampling import flow_abar, model_output_from_x0

    s = 0.63
    x0, eps = torch.randn(5, dtype=torch.float64), torch.randn(5, dtype=torch.float64)
    x = (1 - s) * x0 + s * eps
    v = eps - x0
    got_x0, got_eps = convert_model_output(v, x, flow_abar(s), "flow_prediction")
    assert torch.allclose(got_x0, x0, atol=1e-12) and torch.allclose(got_eps, eps, atol=1e-12)
    assert torch.allclose(model_output_from_x0(x0, x, flow_abar(s), "flow_prediction"), v, atol=1e-12)


@pytest.mark.parametrize("cls", FLOW_SCHEDULERS)
def test_flow_tweedie_estimate_of_the_exact_velocity_is_the_posterior_mean(cls):
    """For N(m, c^2) data the exact velocity gives x0_hat = E[x0 | x_s] = m + (1 - s) c^2 (x_s - (1 - s) m) / var."""
    scheduler = make_scheduler(cls, steps=10)
    rs = ResamplingScheduler(scheduler)
    m, c = 0.5, 0.3
    model = gaussian_denoiser(scheduler, 4, mean=m, std=c)
    x = torch.randn(6, 4, dtype=torch.float64)
    for i in (1, 5, 9):
        s = rs.sigma(i)
        # at the level itself (UniPC hands the model integer timesteps, a fraction of a training step off it)
        out = model(x, s * 1000)
        var = (1 - s) ** 2 * c**2 + s**2
        expected = m + (1 - s) * c**2 * (x - (1 - s) * m) / var
        assert torch.allclose(rs.predict_x0(out, x, rs.abar(i)), expected, atol=1e-9), i


@pytest.mark.parametrize("cls", FLOW_SCHEDULERS)
def test_flow_ancestral_step_is_the_posterior_draw_in_flow_scale(cls):
    """The stochastic step from s to s' < s draws from q(x_s' | x_s, x0_hat): mean (1 - s') x0_hat + s' sqrt(s'^2 -
    var) / s' ... written out: with r = abar_s / abar_s' in VP form, var_vp = (1 - abar_s') / (1 - abar_s) (1 - r)."""
    rs = ResamplingScheduler(make_scheduler(cls, steps=10))
    i = 4
    s, s_next = _flow_levels(rs, i)
    x0, eps = torch.randn(3, 4, dtype=torch.float64), torch.randn(3, 4, dtype=torch.float64)
    x = (1 - s) * x0 + s * eps
    out = rs.ancestral_step(eps - x0, i, x, torch.Generator().manual_seed(9))
    z = torch.randn(x.shape, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    abar, abar_next = (1 - s) ** 2 / ((1 - s) ** 2 + s**2), (1 - s_next) ** 2 / ((1 - s_next) ** 2 + s_next**2)
    var = (1 - abar_next) / (1 - abar) * (1 - abar / abar_next)
    k_next = math.hypot(1 - s_next, s_next)
    expected = k_next * (math.sqrt(abar_next) * x0 + math.sqrt(1 - abar_next - var) * eps + math.sqrt(var) * z)
    assert torch.allclose(out, expected, atol=1e-10)
    # its deterministic part lands on the flow line between x0 and eps at s' when var -> 0 (eta = 0 limit)
    assert math.isclose(k_next * math.sqrt(abar_next), 1 - s_next, abs_tol=1e-12)


def test_flow_inversion_curvature_equals_the_vp_inversion_of_the_same_model():
    """The inversion along the deterministic flow is DDIM's inversion in the flow's scale: a flow-velocity model of a
    mixture gives the same curvature as the epsilon model of the same mixture on the same VP levels."""
    from cdgs_gen import WindowRows
    from cdgs_gen.pruning import inversion_curvature
    from cdgs_gen.resampling import flow_abar
    from cdgs_gen.toy import GaussianMixtureDenoiser

    means = torch.tensor([[0.6, 0.6, -0.2], [-0.6, -0.6, 0.4]])
    flow = GaussianMixtureDenoiser(means, 0.2, None, None, prediction_type="flow_prediction")
    sigmas = torch.tensor([0.05, 0.12, 0.2, 0.31], dtype=torch.float64)
    abars = [float(flow_abar(s)) for s in sigmas]
    # the VP twin: an alphas_cumprod table whose entries are exactly these levels, at timesteps 0..3
    table = torch.tensor(abars + [1e-4] * 6, dtype=torch.float64)
    vp = GaussianMixtureDenoiser(means, 0.2, None, table, prediction_type="epsilon")
    windows = torch.randn(5, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * 0.5
    rows = WindowRows(torch.arange(5), torch.zeros(5, dtype=torch.long), torch.zeros(5, 1, dtype=torch.long))
    flow_timesteps = list(sigmas * 1000)
    g_flow = inversion_curvature(lambda w, t, r: flow(w, t), windows, rows, abars, flow_timesteps, "flow_prediction")
    g_vp = inversion_curvature(lambda w, t, r: vp(w, t), windows, rows, abars, [0, 1, 2, 3], "epsilon")
    assert torch.allclose(g_flow, g_vp, rtol=1e-5)
    assert float(g_vp.min()) > 0


def test_unipc_history_is_reset_and_reindexed():
    scheduler = make_scheduler(unipc_flow, steps=10)
    rs = ResamplingScheduler(scheduler)
    x = torch.randn(3, 4)
    for i in range(3):
        x = rs.step(torch.randn(3, 4), i, x)
    assert scheduler.lower_order_nums > 0 and scheduler.last_sample is not None
    last, last_sample = scheduler.model_outputs[-1].clone(), scheduler.last_sample.clone()
    rs.remap(lambda history: history[torch.tensor([2, 2, 0])])
    assert torch.equal(scheduler.model_outputs[-1], last[[2, 2, 0]])
    assert torch.equal(scheduler.last_sample, last_sample[[2, 2, 0]])
    rs.reset_history()
    assert scheduler.lower_order_nums == 0 and scheduler.last_sample is None
    assert all(m is None for m in scheduler.model_outputs)
    # after a reset, stepping level i again is the first-order step from that level, as on a fresh scheduler
    fresh = ResamplingScheduler(make_scheduler(unipc_flow, steps=10))
    fresh.step(torch.randn(3, 4), 0, torch.randn(3, 4))
    fresh.reset_history()
    out, sample = torch.randn(3, 4), torch.randn(3, 4)
    assert torch.allclose(rs.step(out, 5, sample), fresh.step(out, 5, sample))


def test_scheduler_choices_keep_a_flow_models_parameterisation():
    """`--scheduler unipc` on a FLUX / SD3 config is Wan's flow UniPC with the same shift; `flow-euler` on Wan's
    UniPC is FlowMatchEuler with its shift; a diffusion choice on a flow config (or the reverse) is refused."""
    from pipelines.call import scheduler_from_config

    unipc = scheduler_from_config("unipc", FlowMatchEulerDiscreteScheduler(shift=3.0).config)
    assert isinstance(unipc, UniPCMultistepScheduler)
    assert unipc.config.use_flow_sigmas and unipc.config.prediction_type == "flow_prediction"
    assert unipc.config.flow_shift == 3.0
    euler = scheduler_from_config("flow-euler", unipc_flow(flow_shift=5.0).config)
    assert isinstance(euler, FlowMatchEulerDiscreteScheduler) and euler.config.shift == 5.0
    for scheduler in (unipc, euler):  # both wrap: the swap gives a scheduler the core resamples with
        scheduler.set_timesteps(6)
        assert ResamplingScheduler(scheduler).flow
    with pytest.raises(ValueError, match="'ddim' does not fit a flow-matching model's scheduler config"):
        scheduler_from_config("ddim", FlowMatchEulerDiscreteScheduler().config)
    with pytest.raises(ValueError, match="'flow-euler' does not fit a diffusion"):
        scheduler_from_config("flow-euler", DDIMScheduler().config)
    assert not scheduler_from_config("unipc", DDIMScheduler().config).config.use_flow_sigmas
