import math

import pytest
import torch

from cdgs_gen.synthetic import (
    DEMO_DIR,
    PanoramaWorld,
    VideoWorld,
    check_coherence,
    load_demo_panorama,
    load_demo_video,
    nll_threshold,
)
from cdgs_gen.synthetic.models import DemoTextEncoder, mixture_posterior


@pytest.fixture(scope="module")
def panorama_world():
    world = PanoramaWorld()
    return world, nll_threshold(world, 16) + 0.5


@pytest.fixture(scope="module")
def video_world():
    world = VideoWorld()
    return world, nll_threshold(world, 4) + 0.5


def test_panorama_checker_tells_coherent_from_mixed_and_averaged(panorama_world):
    world, threshold = panorama_world
    g = torch.Generator().manual_seed(0)
    day, night = world.sample("day", 64, 1, g)[0], world.sample("night", 64, 1, g)[0]
    coherent = check_coherence(world, day, 2, 16, 8, threshold)
    assert coherent.coherent and coherent.switches == 0 and set(coherent.styles) == {"day"}
    mixed = torch.cat([day[..., :32], night[..., 32:]], dim=-1)
    report = check_coherence(world, mixed, 2, 16, 8, threshold)
    assert not report.coherent and report.switches == 1
    assert report.out_of_distribution[3]  # the window straddling the cut belongs to neither style
    averaged = check_coherence(world, (day + night) / 2, 2, 16, 8, threshold)
    assert not averaged.coherent and all(averaged.out_of_distribution)


def test_video_checker_tells_one_subject_from_a_switch_and_a_jump(video_world):
    world, threshold = video_world
    g = torch.Generator().manual_seed(1)
    red, blue = world.sample("red", 16, 1, g)[0], world.sample("blue", 16, 1, g)[0]
    assert check_coherence(world, red, 0, 4, 2, threshold).coherent
    switched = check_coherence(world, torch.cat([red[:8], blue[8:]]), 0, 4, 2, threshold)
    assert not switched.coherent and switched.switches == 1
    jump = red.clone()
    jump[8:] = torch.roll(red[8:], shifts=3, dims=-1)  # the subject teleports: motion is not continuous
    assert not check_coherence(world, jump, 0, 4, 2, threshold).coherent


def test_crops_of_a_long_scene_are_in_distribution(panorama_world):
    """The world composes: every crop of one long sample is a plausible window."""
    world, threshold = panorama_world
    scene = world.sample("sunset", 200, 1, torch.Generator().manual_seed(2))[0]
    report = check_coherence(world, scene, 2, 16, 4, threshold)
    assert report.coherent and len(report.styles) == 47


def _noisy_log_density(x, means, covs, abar, log_prior):
    comps = [
        torch.distributions.MultivariateNormal(
            math.sqrt(abar) * m, abar * c + (1 - abar) * torch.eye(len(m))
        ).log_prob(x)
        + lp
        for m, c, lp in zip(means, covs, log_prior)
    ]
    return torch.logsumexp(torch.stack(comps, -1), -1)


@pytest.mark.parametrize("abar", [0.95, 0.3, 0.01])
def test_closed_form_mixture_eps_and_x0_are_exact(abar):
    torch.manual_seed(0)
    k, d = 3, 5
    means = torch.randn(k, d, dtype=torch.float64)
    a = torch.randn(k, d, d, dtype=torch.float64)
    covs = a @ a.transpose(1, 2) / d + 0.1 * torch.eye(d, dtype=torch.float64)
    eigvals, eigvecs = torch.linalg.eigh(covs)
    log_prior = torch.log(torch.tensor([0.2, 0.5, 0.3], dtype=torch.float64))
    x = torch.randn(4, d, dtype=torch.float64, requires_grad=True)
    (score,) = torch.autograd.grad(_noisy_log_density(x, means, covs, abar, log_prior).sum(), x)
    ab = torch.full((4, 1), abar, dtype=torch.float64)
    eps, x0 = mixture_posterior(x.detach(), ab, means, eigvecs, eigvals, log_prior.expand(4, k))
    assert torch.allclose(eps, -math.sqrt(1 - abar) * score, atol=1e-9)
    # Tweedie: E[x0 | x] = (x + (1 - abar) score) / sqrt(abar)
    assert torch.allclose(x0, (x.detach() + (1 - abar) * score) / math.sqrt(abar), atol=1e-8)


def test_x0_at_zero_snr_is_the_prior_mean():
    means = torch.tensor([[1.0, 2.0], [3.0, -1.0]], dtype=torch.float64)
    eye = torch.eye(2, dtype=torch.float64).expand(2, 2, 2)
    eps, x0 = mixture_posterior(
        torch.randn(3, 2, dtype=torch.float64),
        torch.zeros(3, 1, dtype=torch.float64),
        means,
        eye,
        torch.ones(2, 2, dtype=torch.float64),
        torch.zeros(3, 2, dtype=torch.float64),
    )
    assert torch.isfinite(eps).all()
    assert torch.allclose(x0, means.mean(0).expand(3, 2))


def test_text_encoder_marks_style_words():
    enc = DemoTextEncoder(style_token_ids=((5, 6), (7,)), hidden_size=2)
    hidden = enc(torch.tensor([[1, 5, 6, 2, 0], [7, 5, 1, 6, 0]]))[0]
    assert hidden[0, :, 0].tolist() == [0, 1, 0, 0, 0] and hidden[0, :, 1].sum() == 0
    assert hidden[1, :, 0].sum() == 0 and hidden[1, 0, 1] == 1  # "5 1 6" is not the word "5 6"


def test_demo_panorama_loads_offline_and_follows_the_prompt(panorama_world):
    world, threshold = panorama_world
    pipe = load_demo_panorama()
    pipe.set_progress_bar_config(disable=True)
    out = pipe(
        ["a panorama at night", "a desert panorama"],
        height=64,
        width=256,
        num_inference_steps=20,
        guidance_scale=1.0,
        method="multidiffusion",
        num_candidates=1,
        output_type="latent",
        generator=[torch.Generator().manual_seed(s) for s in range(2)],
    )
    reports = [check_coherence(world, z.double(), 2, 16, 8, threshold) for z in out.images]
    assert set(reports[0].styles) == {"night"} and set(reports[1].styles) == {"desert"}
    image = pipe(
        "a day panorama",
        height=64,
        width=256,
        num_inference_steps=4,
        guidance_scale=1.0,
        method="cdgs",
        num_candidates=2,
        max_resample=2,
        generator=torch.Generator().manual_seed(0),
    ).images[0]
    assert image.size == (256, 64)


def test_demo_video_loads_offline_and_generates(video_world):
    world, threshold = video_world
    pipe = load_demo_video()
    pipe.set_progress_bar_config(disable=True)
    out = pipe(
        "a green subject moving",
        num_frames=25,
        num_inference_steps=15,
        guidance_scale=1.0,
        method="multidiffusion",
        num_candidates=1,
        max_sequence_length=32,
        output_type="latent",
        generator=torch.Generator().manual_seed(0),
    )
    assert out.frames.shape == (1, 7, 3, 8, 8)
    report = check_coherence(world, out.frames[0].double(), 0, 4, 2, threshold)
    assert set(report.styles) == {"green"}
    frames = pipe(
        "a blue subject moving",
        num_frames=13,
        num_inference_steps=3,
        guidance_scale=1.0,
        method="multidiffusion",
        num_candidates=1,
        max_sequence_length=32,
        output_type="np",
        generator=torch.Generator().manual_seed(0),
    ).frames
    assert frames.shape == (1, 13, 64, 64, 3)


def test_demo_models_are_small_enough_to_ship():
    size = sum(f.stat().st_size for f in DEMO_DIR.rglob("*") if f.is_file())
    assert size <= 20 * 2**20


def test_fit_script_runs_on_a_tiny_budget_and_is_reproducible(tmp_path):
    from cdgs_gen.synthetic import fit_demo_models as fit

    fit.main(["--out", str(tmp_path / "a"), "--crops", "64"])
    fit.main(["--out", str(tmp_path / "b"), "--crops", "64"])
    from safetensors.torch import load_file

    a = load_file(tmp_path / "a" / "panorama" / "unet" / "diffusion_pytorch_model.safetensors")
    b = load_file(tmp_path / "b" / "panorama" / "unet" / "diffusion_pytorch_model.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    pipe = load_demo_panorama(tmp_path / "a" / "panorama")
    assert type(pipe.unet).__name__ == "DemoPanoramaUNet"


def test_shipped_weights_are_what_the_fit_script_writes(tmp_path):
    from safetensors.torch import load_file

    from cdgs_gen.synthetic import fit_demo_models as fit

    fit.main(["--out", str(tmp_path)])
    for part in ("panorama/unet", "video/transformer"):
        shipped = load_file(DEMO_DIR / part / "diffusion_pytorch_model.safetensors")
        rebuilt = load_file(tmp_path / part / "diffusion_pytorch_model.safetensors")
        assert torch.allclose(shipped["means"], rebuilt["means"], atol=1e-6), part
        assert torch.allclose(shipped["eigvals"], rebuilt["eigvals"], rtol=1e-4, atol=1e-7), part

        def cov(t):  # eigenvector signs are LAPACK's choice; the covariance is not
            return t["eigvecs"] @ torch.diag_embed(t["eigvals"]) @ t["eigvecs"].transpose(1, 2)

        assert torch.allclose(cov(shipped), cov(rebuilt), atol=1e-5), part


def test_loading_the_demo_pipelines_logs_no_warning():
    """The demo's closed-form components are not the parents' classes and it has no safety checker: diffusers' type
    and safety warnings say nothing useful there, so loading prints none (a real checkpoint keeps them)."""
    import logging

    from cdgs_gen.synthetic import load_demo_panorama, load_demo_video

    records = []

    class Keep(logging.Handler):
        def emit(self, record):
            records.append(record)

    handler = Keep(level=logging.WARNING)
    root = logging.getLogger("diffusers")
    root.addHandler(handler)
    try:
        load_demo_panorama()
        load_demo_video()
    finally:
        root.removeHandler(handler)
    assert [r.getMessage() for r in records if r.levelno >= logging.WARNING] == []
    # the loggers are back at their levels: a user's own pipeline still warns
    assert logging.getLogger("diffusers.pipelines.pipeline_utils").level != logging.ERROR


@pytest.mark.parametrize("kind", ["panorama", "video"])
def test_the_flow_form_of_a_demo_model_is_the_same_mixture(kind):
    """At a level both forms reach exactly (an integer timestep of the diffusion table), the flow form's velocity on
    the flow sample k x_vp implies the same Tweedie estimate as the diffusion form's epsilon / v on x_vp."""
    from cdgs_gen.resampling import convert_model_output, flow_sigma

    load = load_demo_panorama if kind == "panorama" else load_demo_video
    diffusion, flow = load(), load(schedule="flow")
    assert type(flow.scheduler).__name__ == "FlowMatchEulerDiscreteScheduler"
    model_d = diffusion.unet if kind == "panorama" else diffusion.transformer
    model_f = flow.unet if kind == "panorama" else flow.transformer
    shape = (3, 3, 8, 16) if kind == "panorama" else (3, 4, 3, 8, 8)
    x_vp = torch.randn(shape, generator=torch.Generator().manual_seed(0))
    for t in (40, 400, 900):
        abar = float(model_d.alphas_cumprod[t])
        s = flow_sigma(abar)
        k = math.hypot(1 - s, s)
        kind_d = model_d.config.prediction_type
        out_d = model_d.predict(x_vp.double(), t, None).double()
        out_f = model_f.predict(k * x_vp.double(), s * 1000, None).double()
        x0_d = convert_model_output(out_d, x_vp.double(), abar, kind_d)[0]
        x0_f = convert_model_output(out_f, k * x_vp.double(), abar, "flow_prediction")[0]
        assert torch.allclose(x0_f, x0_d, atol=1e-4), (t, (x0_f - x0_d).abs().max())
    with pytest.raises(ValueError, match="`schedule` must be one of"):
        load(schedule="rectified")
    with pytest.raises(ValueError, match="needs a closed-form demo model"):  # a network cannot change its output
        from cdgs_gen.synthetic import as_flow_matching

        as_flow_matching(load(world="smooth", trained=True))


def test_the_flow_demo_panorama_follows_the_prompt_and_cdgs_keeps_one_style(panorama_world):
    world, threshold = panorama_world
    pipe = load_demo_panorama(schedule="flow")
    pipe.set_progress_bar_config(disable=True)
    out = pipe(
        ["a panorama at night", "a landscape"],
        height=64,
        width=256,
        num_inference_steps=20,
        guidance_scale=1.0,
        num_candidates=4,
        output_type="latent",
        generator=[torch.Generator().manual_seed(s) for s in range(2)],
    )
    reports = [check_coherence(world, z.double(), 2, 16, 8, threshold) for z in out.images]
    assert set(reports[0].styles) == {"night"} and reports[0].coherent
    assert reports[1].coherent  # the multimodal prompt: one style throughout, whichever
