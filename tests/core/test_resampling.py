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
)
from helpers import ALL_SUPPORTED, make_scheduler

from cdgs_gen import ResamplingScheduler, SearchHooks, convert_model_output, resample_count, supported_scheduler_names


@pytest.mark.parametrize(
    "cls",
    [
        PNDMScheduler,
        HeunDiscreteScheduler,
        LMSDiscreteScheduler,
        DPMSolverSinglestepScheduler,
        FlowMatchEulerDiscreteScheduler,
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
    ],
)
def test_eta_is_refused_where_the_step_would_ignore_it(cls, honours):
    wrapped = ResamplingScheduler(make_scheduler(cls))
    wrapped.check_eta(0.0)  # always allowed
    if honours:
        wrapped.check_eta(0.5)
    else:
        with pytest.raises(ValueError, match=f"`eta` 0.5 has no effect with {cls.__name__}"):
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
