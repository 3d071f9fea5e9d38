"""Flow matching is the same method in another scale: every search run on a flow-matching schedule with a velocity
model equals, to float precision, the run on a DDIM schedule whose VP levels are the flow's with the epsilon model of
the same data.

Why this holds exactly: a flow sample is ``x_s = k x_vp`` with ``k = sqrt((1 - s)^2 + s^2)``, and one flow Euler step
``x_s' = x_s + (s' - s) v = (1 - s') x0 + s' eps`` is DDIM's eta = 0 step ``sqrt(abar') x0 + sqrt(1 - abar') eps``
written in that scale. So if the core's kernels (renoise, anchors' matched noise, the ancestral refill step, the
inversion of the curvature score, reconstruction guidance) are right for flow samples, the two runs draw the same
noise in the same order and land on the same clean sample (both scales are 1 at the clean end), up to the float32
arithmetic of FlowMatchEuler's step (it upcasts to float32 whatever the sample's dtype): ``ATOL``.
"""

import math

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler, FlowMatchEulerDiscreteScheduler
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.resampling import flow_abar
from cdgs_gen.search import Anchors
from cdgs_gen.toy import GaussianMixtureDenoiser

STEPS = 10
ATOL = 2e-5  # ~30-100 float32 steps of values ~1 (the VP run is float64 throughout)
SIGMAS = [0.96 - 0.1 * j for j in range(STEPS)]  # 0.96 .. 0.06: every level noisy, none at zero SNR


def _twins():
    """A FlowMatchEuler schedule at SIGMAS, and a DDIM schedule whose timesteps 900, 800, .., 0 sit on exactly the
    same VP levels (log-linear alphas_cumprod between them; alpha-bar 1 after the last step, as the flow's 0)."""
    flow = FlowMatchEulerDiscreteScheduler()
    flow.set_timesteps(sigmas=SIGMAS)
    levels = torch.tensor([float(flow_abar(s)) for s in SIGMAS[::-1]], dtype=torch.float64)  # at t = 0, 100, .., 900
    t = torch.arange(1000, dtype=torch.float64)
    log_ac = torch.from_numpy(np.interp(t.numpy(), (torch.arange(STEPS) * 100.0).numpy(), levels.log().numpy()))
    log_ac = torch.where(t > 900, levels[-1].log() + (t - 900) * (levels[-1].log() - levels[-2].log()) / 100, log_ac)
    ac = log_ac.exp()
    betas = 1 - ac / torch.cat([torch.ones(1, dtype=torch.float64), ac[:-1]])
    ddim = DDIMScheduler(trained_betas=betas.numpy(), clip_sample=False, set_alpha_to_one=True)
    ddim.set_timesteps(STEPS)
    assert ddim.timesteps.tolist() == list(range(900, -1, -100))
    return flow, ddim


def _run(config, anchors=None, flow_side=True):
    flow, ddim = _twins()
    means = torch.tensor([[0.7] * 4, [-0.7] * 4])
    if flow_side:
        scheduler = flow
        model = GaussianMixtureDenoiser(means, 0.25, None, None, prediction_type="flow_prediction")
    else:
        scheduler = ddim
        model = GaussianMixtureDenoiser(means, 0.25, None, ddim.alphas_cumprod, prediction_type="epsilon")
    rs = ResamplingScheduler(scheduler)
    gen = torch.Generator().manual_seed(4)
    vp_noise = torch.randn(config.num_candidates or 1, 12, dtype=torch.float64, generator=gen)
    k0 = math.hypot(1 - SIGMAS[0], SIGMAS[0])
    latents = vp_noise * (k0 if flow_side else 1.0)
    result = guided_search(
        lambda w, t, rows: model(w, t, rows),
        latents,
        rs,
        WindowCompositor({1: plan_windows(12, 4, 2)}),
        config,
        generator=torch.Generator().manual_seed(11),
        anchors=anchors,
        hooks=SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True)),
    )
    return result


CONFIGS = {
    "cdgs (default)": CDGSConfig.panorama(num_candidates=4),
    "cdgs (paper)": CDGSConfig.paper_panorama(num_candidates=4, max_resample=3),
    "multidiffusion": CDGSConfig(method="multidiffusion", num_candidates=1),
    "sequential, reconstruction guidance": CDGSConfig(
        method="sequential", num_candidates=3, held_positions="reconstruction"
    ),
    "resample": CDGSConfig(method="resample", num_candidates=2, max_resample=3),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_a_flow_run_is_the_vp_run_in_the_flows_scale(name):
    config = CONFIGS[name]
    flow, vp = _run(config, flow_side=True), _run(config, flow_side=False)
    assert flow.latents.shape == vp.latents.shape
    assert torch.allclose(flow.latents, vp.latents, atol=ATOL), (flow.latents - vp.latents).abs().max()
    # not a vacuous match: the search did move the samples to the data's modes
    assert float(vp.latents.abs().mean()) > 0.4


def test_a_flow_run_with_anchors_is_the_vp_run_and_keeps_them():
    mask = torch.zeros(1, 12, dtype=torch.bool)
    mask[0, :3] = True
    anchors = Anchors(mask=mask, values=torch.full((1, 12), -0.7, dtype=torch.float64))
    config = CDGSConfig.panorama(num_candidates=4)
    flow, vp = _run(config, anchors, flow_side=True), _run(config, anchors, flow_side=False)
    assert torch.allclose(flow.latents, vp.latents, atol=ATOL), (flow.latents - vp.latents).abs().max()
    assert torch.allclose(flow.latents[:, :3], torch.full_like(flow.latents[:, :3], -0.7), atol=1e-6)
