"""Seams: the smooth worlds, the every-offset checker, the seam measure, and the options that remove seams
(harmonisation pass, feathered overlap weights, late resampling), analytic where possible (exact-score models)."""

import numpy as np
import pytest
import torch
from diffusers import DDIMScheduler

from cdgs_gen import CDGSConfig, ResamplingScheduler, WindowCompositor, harmonize, plan_windows
from cdgs_gen.synthetic import (
    PanoramaWorld,
    VideoWorld,
    boundary_energy,
    check_coherence,
    check_every_offset,
    load_demo_panorama,
    nll_threshold,
    seam_cost,
    seam_ratio,
    window_gaps,
)


def _seamed(scene: torch.Tensor, stride: int, jump: float) -> torch.Tensor:
    """`(3, H, W)`: every stride-wide block of columns shifted by +-jump in turn: a step at every window boundary."""
    shift = torch.zeros(scene.shape[-1], dtype=scene.dtype)
    for k, start in enumerate(range(0, scene.shape[-1], stride)):
        shift[start : start + stride] = jump if k % 2 else 0.0
    return scene + shift


@pytest.fixture(scope="module")
def smooth_scenes():
    world = PanoramaWorld().smooth()
    gen = torch.Generator().manual_seed(3)
    return world, torch.cat([world.sample(s, 128, 3, gen) for s in world.style_names()])  # (12, 3, 8, 128)


def test_smooth_world_lowers_the_noise_floor_variance_a_hundredfold():
    for world in (PanoramaWorld(), VideoWorld()):
        assert world.smooth().noise_std == pytest.approx(world.noise_std / 10)
        assert world.smooth().is_smooth and not world.is_smooth
    with pytest.raises(ValueError, match="floor_ratio"):
        PanoramaWorld().smooth(0.0)


def test_a_seam_costs_about_a_hundred_times_more_on_the_smooth_world():
    default = seam_cost(PanoramaWorld(), axis=2, window=16, jump=0.047)
    smooth = seam_cost(PanoramaWorld().smooth(), axis=2, window=16, jump=0.047)
    # a step d over the second half of a window costs about n d^2 / (2 floor^2) nats (mostly in noise directions)
    assert 60 < smooth["nats_per_value"] / default["nats_per_value"] < 140
    assert smooth["in_distribution"] == 0.0
    # today's checker allows 0.5 nats per value above its quantile: this seam (0.34 per value) passes under it
    assert default["nats_per_value"] < 0.5


def test_every_offset_checker_sees_a_seam_the_margin_hid():
    world = PanoramaWorld()
    gen = torch.Generator().manual_seed(0)
    scene = world.sample("day", 64, 1, gen)[0]
    seamed = _seamed(scene, 8, 0.047)
    quantile = nll_threshold(world, 16)
    assert check_coherence(world, seamed, 2, 16, 8, quantile + 0.5).coherent  # the old checker lets it through
    assert not check_every_offset(world, seamed, 2, 16, quantile).coherent
    assert check_every_offset(world, scene, 2, 16, quantile).coherent


def test_seam_ratio_is_one_on_lone_samples_and_large_on_a_constructed_seam(smooth_scenes):
    world, scenes = smooth_scenes
    gaps = window_gaps(128, 8)
    at = sum(boundary_energy(s, 2, gaps)[0] for s in scenes)
    elsewhere = sum(boundary_energy(s, 2, gaps)[1] for s in scenes)
    assert 0.8 < at / elsewhere < 1.25
    seamed = torch.stack([_seamed(s, 8, 0.05) for s in scenes])
    assert min(seam_ratio(s, 2, gaps) for s in seamed) > 3
    # the same on the decoded picture (the demo VAE's bilinear x8: a latent step spreads over 8 pixels)
    pipe = load_demo_panorama()
    clean_px = pipe.vae.decode(scenes.float()).sample
    seamed_px = pipe.vae.decode(seamed.float()).sample
    pooled = [sum(boundary_energy(p, 2, gaps, band=8)[i] for p in clean_px) for i in (0, 1)]
    assert 0.75 < pooled[0] / pooled[1] < 1.3
    assert min(seam_ratio(p, 2, gaps, band=8) for p in seamed_px) > 2
    with pytest.raises(ValueError, match="gaps"):
        seam_ratio(scenes[0], 2, [])


def test_video_seam_ratio_reads_the_causal_decode():
    world = VideoWorld().smooth()
    clip = world.sample("red", 12, 1, torch.Generator().manual_seed(1))[0]  # (F, 3, S, S)
    jumped = clip.clone()
    jumped[6:] += 0.1  # a step between latent frames 5 and 6
    from cdgs_gen.synthetic import load_demo_video

    vae = load_demo_video().vae
    decoded = vae.decode(jumped.permute(1, 0, 2, 3)[None].float()).sample[0]  # (3, 45, 64, 64)
    at_six, _ = boundary_energy(decoded, 1, [6], band=4, offset=4)
    at_three, _ = boundary_energy(decoded, 1, [3], band=4, offset=4)
    assert at_six > 10 * at_three


@pytest.fixture(scope="module")
def exact_smooth():
    from cdgs_gen.synthetic.fit_demo_models import build_panorama_pipeline

    world = PanoramaWorld().smooth()
    unet = build_panorama_pipeline(world=world, exact=True).unet
    scheduler = DDIMScheduler(
        beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", set_alpha_to_one=True, steps_offset=1
    )
    scheduler.set_timesteps(50)

    def predict(windows, t, rows):
        return unet(windows, t).sample

    compositor = WindowCompositor({3: plan_windows(128, 16, 8)})
    return world, predict, ResamplingScheduler(scheduler), compositor


def test_harmonisation_keeps_a_seamless_sample_in_distribution_and_near_itself(exact_smooth, smooth_scenes):
    world, predict, scheduler, compositor = exact_smooth
    scenes = smooth_scenes[1].float()  # three exact scenes of each style
    out = harmonize(predict, scenes, scheduler, compositor, CDGSConfig(), torch.Generator().manual_seed(0))
    threshold = nll_threshold(world, 16)
    before = [check_every_offset(world, s.double(), 2, 16, threshold) for s in scenes]
    after = [check_every_offset(world, s.double(), 2, 16, threshold) for s in out]
    for b, a in zip(before, after):
        assert a.switches == 0 and a.styles[0] == b.styles[0]
        # typical crops stay typical: deterministic DDIM under-disperses a Gaussian's low-variance directions, so
        # crops may become *more* likely, not less; and no crop moves by a seam's cost (a step of 0.02 costs 6 nats
        # per value on this world; DDIM's 10 late steps leave one scene's worst crop 2 nats above the quantile)
        assert a.mean_nll < b.mean_nll + 0.3 and a.worst_nll < threshold + 2.5
    assert np.mean([a.coherent for a in after]) >= 0.75
    gaps = window_gaps(128, 8)
    pooled = [sum(boundary_energy(s, 2, gaps)[i] for s in out) for i in (0, 1)]
    assert 0.8 < pooled[0] / pooled[1] < 1.25

    # what survives is the style; the ridge's course is redrawn more the earlier the pass starts (abar 0.46 at 0.6,
    # 0.92 at 0.9)
    def ridge_correlation(out):
        values = []
        for k, (a, b) in enumerate(zip(scenes, out)):
            mean, loading = world.profile(world.style_names()[k // 3])
            course = [((x.double() - mean[..., None]) * loading[..., None]).sum((0, 1)) for x in (a, b)]
            values.append(np.corrcoef(course[0].numpy(), course[1].numpy())[0, 1])
        return float(np.mean(values))

    def run(start):
        config = CDGSConfig(harmonize_from=start)
        return harmonize(predict, scenes, scheduler, compositor, config, torch.Generator().manual_seed(0))

    late, early = ridge_correlation(run(0.9)), ridge_correlation(run(0.6))
    assert late > 0.8 and late > early + 0.2


def test_harmonisation_removes_a_constructed_seam(exact_smooth, smooth_scenes):
    world, predict, scheduler, compositor = exact_smooth
    seamed = torch.stack([_seamed(s, 8, 0.03) for s in smooth_scenes[1]]).float()
    threshold = nll_threshold(world, 16)
    # a step of 0.03 costs about 14 nats per value on this world: every seamed scene is far out of distribution
    assert all(check_every_offset(world, s.double(), 2, 16, threshold).worst_nll > threshold + 5 for s in seamed)
    out = harmonize(predict, seamed, scheduler, compositor, CDGSConfig(), torch.Generator().manual_seed(0))
    assert all(check_every_offset(world, s.double(), 2, 16, threshold).worst_nll < threshold + 1.0 for s in out)
    gaps = window_gaps(128, 8)
    pooled = [sum(boundary_energy(s, 2, gaps)[i] for s in out) for i in (0, 1)]
    assert pooled[0] / pooled[1] < 1.3
    # a flat (uniform) average on the plan's own fixed windows does not: a border is shared by one window, others
    # by two
    flat = CDGSConfig(blend="uniform", harmonize_stride=8, harmonize_resample=1, moving_windows=False)
    out_flat = harmonize(predict, seamed, scheduler, compositor, flat, torch.Generator().manual_seed(0))
    flat_pooled = [sum(boundary_energy(s, 2, gaps)[i] for s in out_flat) for i in (0, 1)]
    assert flat_pooled[0] / flat_pooled[1] > pooled[0] / pooled[1] + 0.3


def test_harmonize_refuses_a_config_without_a_pass(exact_smooth):
    _, predict, scheduler, compositor = exact_smooth
    with pytest.raises(ValueError, match="harmonize_from"):
        harmonize(predict, torch.zeros(1, 3, 8, 128), scheduler, compositor, CDGSConfig(harmonize_from=1.0))


def test_the_default_cdgs_is_seamless_on_the_smooth_panorama_world_and_the_old_default_is_not():
    pipe = load_demo_panorama(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    world = PanoramaWorld().smooth()
    threshold = nll_threshold(world, 16)

    def generate(config):
        seeds, b = 3, config.population
        gens = [torch.Generator().manual_seed(100 * s + k) for s in range(seeds) for k in range(b)]
        out = pipe(
            ["a wide landscape panorama"] * seeds,
            height=64,
            width=512,
            num_inference_steps=30,
            guidance_scale=1.0,
            output_type="latent",
            generator=gens,
            search=config,
        )
        lat = out.images.double()
        coherent = [check_every_offset(world, z, 2, 16, threshold).coherent for z in lat]
        gaps = window_gaps(lat.shape[-1], 8)
        pooled = [sum(boundary_energy(z, 2, gaps)[i] for z in lat) for i in (0, 1)]
        return coherent, pooled[0] / pooled[1]

    coherent, seam = generate(CDGSConfig.panorama())
    old_coherent, old_seam = generate(CDGSConfig.panorama(harmonize_from=1.0))
    assert all(coherent) and seam < 1.3
    assert old_seam > 1.6 and old_seam > seam + 0.5


def test_seam_options_are_validated_and_act_where_they_should():
    with pytest.raises(ValueError, match="harmonize_from.*sequential"):
        CDGSConfig(composition="overlap", harmonize_from=0.5)
    with pytest.raises(ValueError, match="harmonize_from"):
        CDGSConfig(harmonize_from=1.5)
    with pytest.raises(ValueError, match="blend"):
        CDGSConfig(blend="cosine")
    with pytest.raises(ValueError, match="resample_between"):
        CDGSConfig(resample_between=(0.8, 0.2))
    with pytest.raises(ValueError, match="harmonize_resample"):
        CDGSConfig(harmonize_resample=0)
    with pytest.raises(ValueError, match="harmonize_stride"):
        CDGSConfig(harmonize_stride=0)
    # the method's default: a pass for cdgs on the sequential composition, none for the baselines
    assert CDGSConfig().effective_harmonize_from == 0.75  # 0.8 before stop 51; the presets keep it
    assert CDGSConfig.full_search().harmonize_from == CDGSConfig.short_search().harmonize_from == 0.8
    assert CDGSConfig(method="sequential").effective_harmonize_from == 1.0
    assert CDGSConfig.paper_panorama().harmonize_level(50) is None
    assert CDGSConfig(method="multidiffusion").harmonize_level(50) is None
    assert [CDGSConfig().harmonize_level(n) for n in (50, 40, 30, 28, 9, 4)] == [38, 30, 22, 21, 7, 3]
    late = CDGSConfig(method="resample", max_resample=4, resample_schedule="constant", resample_between=(0.5, 1.0))
    assert [late.resample_at(i, 10) for i in range(10)] == [1] * 5 + [4] * 5


def test_feathered_blend_ramps_across_the_overlap_and_multiplies_window_weights():
    plan = plan_windows(12, 8, 4)  # two windows: [0, 8) and [4, 12)
    values = torch.stack([torch.zeros(1, 8), torch.ones(1, 8)])  # window 0 says 0, window 1 says 1
    uniform = WindowCompositor({2: plan}).merge(values, 1)[0, 0]
    feathered = WindowCompositor({2: plan}).with_blend("feathered").merge(values, 1)[0, 0]
    assert torch.allclose(uniform[4:8], torch.full((4,), 0.5))
    # ramps 1 2 3 4 4 3 2 1: at overlap position j the weights are (4 - j, 1 + j) for j = 0..3 -> (1 + j) / 5
    assert torch.allclose(feathered[4:8], torch.tensor([1, 2, 3, 4]) / 5.0)
    weights = torch.ones(2, 8, dtype=torch.float64)
    weights[1, 0] = 0.1
    both = WindowCompositor({2: plan}, blend="feathered", window_weights={2: weights}).merge(values, 1)[0, 0]
    assert float(both[4]) == pytest.approx(0.1 / (4 + 0.1))


def test_reconstruction_guidance_matches_the_hand_computed_gradient_on_a_gaussian():
    """x0 ~ N(0, S) in two dimensions, exact epsilon model; position 0 held at value h. With
    M = sqrt(abar) S (abar S + (1 - abar) I)^-1 the model's x0 estimate is M x, so the guided estimate of the free
    position is (M x)_1 + w_r sqrt(abar) (h - (M x)_0) M_01."""
    from cdgs_gen import Anchors
    from cdgs_gen.reconstruction import guided_model_output

    cov = torch.tensor([[1.0, 0.8], [0.8, 1.0]], dtype=torch.float64)
    sched = DDIMScheduler(beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012)
    sched.set_timesteps(10)
    scheduler = ResamplingScheduler(sched)
    i = 6
    abar = scheduler.abar(i)
    noisy_cov = abar * cov + (1 - abar) * torch.eye(2, dtype=torch.float64)

    def predict(windows, t, rows):  # exact eps of N(0, S) at the level of t (one level per call here)
        return (1 - abar) ** 0.5 * windows @ torch.linalg.inv(noisy_cov).T

    compositor = WindowCompositor({1: plan_windows(2, 2, 1)})
    x = torch.tensor([[0.3, -1.2], [1.5, 0.4]], dtype=torch.float64)
    held_value = torch.tensor([[0.9, 0.0], [-0.5, 0.0]], dtype=torch.float64)
    held = Anchors(mask=torch.tensor([[True, False]]).expand(2, 2), values=held_value)
    rows = compositor.rows(2)
    t = scheduler.timesteps[i]
    # autograd's gradient exactly; the forward difference to its rounding (the Jacobian m is symmetric here)
    for gradient, tolerance in (("backward", 1e-10), ("finite_difference", 1e-7)):
        for weight in (1.0, 3.0):
            model_in = scheduler.model_input(x, i)
            out = guided_model_output(predict, model_in, i, t, rows, held, scheduler, compositor, weight, gradient)
            x0 = scheduler.predict_x0(out, x, abar)
            m = abar**0.5 * cov @ torch.linalg.inv(noisy_cov)
            plain = x @ m.T
            expected = plain[:, 1] + weight * abar**0.5 * (held_value[:, 0] - plain[:, 0]) * m[0, 1]
            assert torch.allclose(x0[:, 1], expected, rtol=0, atol=tolerance)
            assert torch.allclose(x0[:, 0], plain[:, 0], atol=1e-10)  # held: the model's own estimate
    # two calls of two rows each way: a backward pass counted twice, a forward difference once
    assert compositor.stats.by_phase["guidance"] == 2 * 2 * 2 + 2 * 2


def test_reconstruction_guidance_runs_through_a_pipeline_under_no_grad():
    from cdgs_gen.synthetic import load_demo_video

    pipe = load_demo_video(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    kwargs = dict(num_frames=49, num_inference_steps=8, guidance_scale=1.0, output_type="latent")
    config = CDGSConfig(method="sequential", num_candidates=1, held_positions="reconstruction")
    guided = pipe("a red subject moving", generator=torch.Generator().manual_seed(0), search=config, **kwargs)
    plain = pipe(
        "a red subject moving",
        generator=torch.Generator().manual_seed(0),
        search=config.replace(held_positions="replace"),
        **kwargs,
    )
    assert torch.isfinite(guided.frames).all()
    assert guided.window_evaluations["guidance"] > 0 and "guidance" not in plain.window_evaluations
    # the first window holds nothing (identical); later windows are guided (different)
    assert torch.equal(guided.frames[0, :4], plain.frames[0, :4])
    assert not torch.allclose(guided.frames[0, 6:], plain.frames[0, 6:])
    with pytest.raises(ValueError, match="held_positions"):
        CDGSConfig(held_positions="blend")
    with pytest.raises(ValueError, match="reconstruction_weight"):
        CDGSConfig(reconstruction_weight=0.0)


@pytest.mark.parametrize("schedule", ["diffusion", "flow"])
@pytest.mark.parametrize("kind", ["panorama", "video"])
def test_the_trained_demo_networks_load_with_from_pretrained_and_keep_the_styles_apart(kind, schedule):
    """The shipped networks are the real diffusers classes; conditioned on a style word they make that style (a
    check that the weights learned something the exact checker can read), and their quality report is shipped. The
    flow-trained ones come with FlowMatchEuler and predict the velocity."""
    import json

    from diffusers import CogVideoXTransformer3DModel, UNet2DConditionModel

    from cdgs_gen.synthetic import DEMO_DIR, load_demo_video

    load = load_demo_panorama if kind == "panorama" else load_demo_video
    pipe = load(world="smooth", trained=True, schedule=schedule)
    pipe.set_progress_bar_config(disable=True)
    flow = type(pipe.scheduler).__name__ == "FlowMatchEulerDiscreteScheduler"
    assert flow == (schedule == "flow")
    model = pipe.unet if kind == "panorama" else pipe.transformer
    assert isinstance(model, UNet2DConditionModel if kind == "panorama" else CogVideoXTransformer3DModel)
    world = (PanoramaWorld() if kind == "panorama" else VideoWorld()).smooth()
    style = world.style_names()[1]
    prompt = f"a {style} landscape panorama" if kind == "panorama" else f"a {style} subject moving"
    size = dict(height=64, width=128) if kind == "panorama" else dict(num_frames=13, max_sequence_length=32)
    out = pipe(
        [prompt] * 2,
        num_inference_steps=20,
        guidance_scale=1.0,
        output_type="latent",
        generator=[torch.Generator().manual_seed(s) for s in range(2)],
        search=CDGSConfig(method="multidiffusion", num_candidates=1),
        **size,
    )
    samples = (out.images if kind == "panorama" else out.frames).double()
    window = 16 if kind == "panorama" else 4
    best = world.window_nll(samples, window).argmin(dim=1)
    assert (best == 1).all()
    folder = f"{kind}_smooth_flow_trained" if flow else f"{kind}_smooth_trained"
    report = json.loads((DEMO_DIR / folder / "quality.json").read_text())
    assert 0 <= report["lone_in_distribution"] <= 1 and report["training"]["steps"] > 1000
    with pytest.raises(ValueError, match="trained"):
        load(world="default", trained=True)


def test_a_moving_grid_leaves_no_imprint_of_window_borders_where_a_fixed_grid_does(exact_smooth, smooth_scenes):
    """A model that is wrong at its window borders (as a conv net trained on whole windows is: zero padding) leaves
    its error where the pass's window borders fall: with a fixed grid at stride 4, the same positions at every step,
    so the output's deviation from the unbiased pass is periodic in 4 (every plan gap is one of those positions).
    The moving grid (a new offset at every evaluation, every offset at the last one) leaves almost no periodic part,
    and a smaller deviation overall."""
    world, predict, scheduler, compositor = exact_smooth

    def border_biased(windows, t, rows):
        out = predict(windows, t, rows).clone()
        out[..., :2] += 2.0  # an epsilon error in the first and last two columns of every window
        out[..., -2:] -= 2.0
        return out

    scenes = smooth_scenes[1].float()

    def deviation(moving):
        """The periodic part (rms of its 4 phase means) and the rms of the interior deviation profile."""
        config = CDGSConfig(moving_windows=moving)
        runs = [
            harmonize(model, scenes, scheduler, compositor, config, torch.Generator().manual_seed(0))
            for model in (predict, border_biased)
        ]
        d = (runs[1] - runs[0])[..., 16:112].double().mean((0, 1, 2))  # away from the flush end windows
        d = d - d.mean()
        return d.reshape(-1, 4).mean(0).pow(2).mean().sqrt(), d.pow(2).mean().sqrt()

    (fixed_periodic, fixed_rms), (moving_periodic, moving_rms) = deviation(False), deviation(True)
    assert fixed_periodic > 0.95 * fixed_rms  # a fixed grid: all of it periodic
    assert moving_periodic < fixed_periodic / 20 and moving_rms < fixed_rms / 3
    assert CDGSConfig().harmonization().moving_windows is True  # the default pass moves its grid
    assert CDGSConfig(method="multidiffusion").moving_windows is None  # the baselines keep the fixed plan
    with pytest.raises(ValueError, match="moving_windows"):
        CDGSConfig(moving_windows="yes")
    with pytest.raises(ValueError, match="moving_windows"):
        CDGSConfig(method="spotdiffusion", moving_windows=True)
