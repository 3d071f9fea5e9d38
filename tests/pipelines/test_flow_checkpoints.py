"""The flow-matching families as they ship (config JSON fixtures in ``testing/checkpoints``, values from the
checkpoints' config.json and diffusers' conversion scripts), built on the meta device: parameter counts pin each
fixture to its real architecture, and every pipeline's checks pass at the family's real default size with the
window plan the family should get."""

import pytest
import torch

from cdgs_gen.eval.benchmarks.family_plans import panorama_plans, video_plans
from cdgs_gen.pipelines.conditioning import guider_cfg
from cdgs_gen.testing import checkpoint_pipeline, meta_pipeline


def _params(model) -> int:
    return sum(p.numel() for p in model.parameters())


# (fixture, transformer parameters: exact, from the fixture's architecture; the published size it matches)
COUNTS = [
    ("flux1_dev", 11_901_408_320, 12e9),  # FLUX.1's "12B"; 11,901,408,320 is the count diffusers' dev model reports
    ("flux1_schnell", 11_891_178_560, 12e9),  # no guidance embedder
    ("sd35_large", 8_056_627_520, 8.1e9),
    ("sd35_medium", 2_243_171_520, 2.5e9),  # the card's 2.5B counts more than the MMDiT-X transformer
    ("wan21_t2v_1_3b", 1_418_996_800, 1.3e9),
    ("wan21_t2v_14b", 14_288_491_584, 14e9),
    ("wan22_ti2v_5b", 4_999_787_712, 5e9),
    ("wan22_t2v_a14b", 14_288_491_584, 14e9),  # each of the two experts
    ("ltx_video_0_9", 1_923_385_472, 2e9),
    ("z_image_turbo", 6_154_908_736, 6e9),  # Z-Image's "6B" single-stream DiT
    # Qwen-Image's "20B" MMDiT: 40,860,802,176 bytes of bf16 weights in the checkpoint's safetensors index
    ("qwen_image", 20_430_401_088, 20e9),
    ("flux2_klein_4b", 3_875_544_576, 4e9),  # FLUX.2 [klein] 4B, step-distilled
    ("flux2_klein_base_4b", 3_875_544_576, 4e9),
    ("flux2_klein_9b", 9_078_581_248, 9e9),
    ("flux2_dev", 32_223_281_152, 32e9),  # FLUX.2 [dev]'s "32B"
    ("hunyuan_video15_480p_t2v", 8_326_608_160, 8.3e9),  # HunyuanVideo 1.5's "8.3B"
]


@pytest.mark.parametrize("name,exact,published", COUNTS)
def test_fixtures_build_the_real_architectures(name, exact, published):
    pipe = meta_pipeline(name)
    count = _params(pipe.transformer)
    assert count == exact
    assert abs(count / published - 1) < 0.12  # the family's advertised size
    if name == "wan22_t2v_a14b":
        assert _params(pipe.transformer_2) == exact and pipe.config.boundary_ratio == 0.875
    if name == "wan22_ti2v_5b":
        assert pipe.config.expand_timesteps and pipe.vae_scale_factor_spatial == 16 and pipe.vae.config.z_dim == 48


def test_the_panorama_families_plan_seven_1024px_windows_at_1024x4096():
    rows = {(r["checkpoint"], r["method"]): r for r in panorama_plans()}
    names = ("flux1_dev", "flux1_schnell", "sd35_large", "sd35_medium", "z_image_turbo", "qwen_image")
    for name in (*names, "flux2_dev", "flux2_klein_4b", "flux2_klein_base_4b"):
        cdgs = rows[(name, "cdgs")]
        assert (cdgs["window"], cdgs["stride"], cdgs["windows"]) == (128, 64, 7)
        assert cdgs["tokens per window"] == 4096  # 64 x 64 tokens: FLUX's and SD3's own 1024-px image
        md = rows[(name, "multidiffusion")]
        assert sum(md["evaluations"].values()) == 7 * md["steps"]
    # the default search within 2.5x MultiDiffusion's evaluations at 28 and 40 steps (2.46x and 2.42x since stop
    # 52's one-level score, 2.85x and 2.70x before: docs/cost.md); it renders the winner alone, so its price is fixed
    for name in ("flux1_dev", "sd35_large", "sd35_medium"):
        cdgs, md = (sum(rows[(name, m)]["evaluations"].values()) for m in ("cdgs", "multidiffusion"))
        assert 2.0 < cdgs / md <= 2.5
        assert cdgs == rows[(name, "cdgs")]["at most"]


def test_the_wan_families_plan_native_clip_windows_from_81_to_321_frames():
    rows = {(r["checkpoint"], r["method"], r["size"].split()[0]): r for r in video_plans()}
    for name in ("wan21_t2v_1_3b", "wan21_t2v_14b", "wan22_ti2v_5b", "wan22_t2v_a14b"):
        one, four = rows[(name, "cdgs", "81")], rows[(name, "cdgs", "321")]
        assert (one["window"], one["windows"]) == (21, 1)  # 81 frames: one native clip
        assert (four["window"], four["stride"], four["windows"]) == (21, 11, 7)  # 321 frames: 81 latent frames
    assert rows[("wan22_ti2v_5b", "cdgs", "321")]["latent"] == "81x30x52"  # its 16x spatial VAE
    # LTX-Video: 8x temporal, 32x spatial; 641 frames at 704x480 = 81 latent frames of 15 x 22, 7 windows of 21
    ltx = rows[("ltx_video_0_9", "cdgs", "641")]
    assert (ltx["latent"], ltx["window"], ltx["stride"], ltx["windows"]) == ("81x15x22", 21, 11, 7)
    assert ltx["tokens per window"] == 21 * 15 * 22


@pytest.mark.parametrize("name", ["flux1_dev", "sd35_large"])
def test_real_size_checks_refuse_what_the_real_model_cannot_take(name):
    pipe = meta_pipeline(name)
    if name == "flux1_dev":  # FluxPipeline rounds a size off its 16-px grid down (with a warning): so does ours
        args, _ = pipe.resolve_call(prompt="x", height=1024, width=4100)
        assert (args.height, args.width) == (1024, 4096)
    else:  # SD3's parent refuses it, in its own words
        with pytest.raises(ValueError, match="divisible by 16"):
            pipe.validate_call(prompt="x", height=1024, width=4100)
    with pytest.raises(ValueError, match="`window_size` 600 latent px is wider than the panorama"):
        pipe.validate_call(prompt="x", height=1024, width=4096, window_size=600)


def test_z_image_turbo_at_its_real_size_is_the_parent_at_one_window_and_refuses_its_parents_grid():
    """Z-Image-Turbo (static shift 3, 9 steps, no CFG on its card): a 1024-px image is one window, the parent's
    sampler; 1024x4096 is 7 windows of the model's 4096 tokens; a width off the 16-px grid is the parent's error."""
    pipe = meta_pipeline("z_image_turbo")
    args, config = pipe.resolve_call(prompt="x", num_inference_steps=9, guidance_scale=0.0)
    assert (args.height, args.width, args.window_size, config.population) == (1024, 1024, 128, 1)
    assert pipe._window_tokens(args) == 4096
    with pytest.raises(ValueError, match="Width must be divisible by 16"):
        pipe.validate_call(prompt="x", height=1024, width=4100)


def test_qwen_image_at_its_real_size_is_the_parent_at_one_window_and_rounds_as_its_parent():
    """Qwen-Image (dynamic exponential shift stretched to 0.02, true CFG): the parent's default 1024-px image is one
    window with no population; 1024x4096 is 7 windows of 4096 tokens; a width off the 16-px grid is rounded down, as
    the parent does; the VAE has 8 px per latent px and the panorama 16 latent channels."""
    pipe = meta_pipeline("qwen_image")
    args, config = pipe.resolve_call(prompt="x", negative_prompt=" ")
    assert (args.height, args.width, args.window_size, config.population) == (1024, 1024, 128, 1)
    args, _ = pipe.resolve_call(prompt="x", negative_prompt=" ", height=1024, width=4100)
    assert (args.width, pipe._window_tokens(args), pipe._latent_channels()) == (4096, 4096, 16)
    assert pipe.vae_scale_factor == 8 and pipe.scheduler.config.shift_terminal == 0.02


def test_flux2_klein_checkpoints_carry_their_distilled_flag_and_take_the_parents_one_window():
    """The step-distilled repos set is_distilled (no CFG: the parent ignores guidance there); the base repos run CFG
    against the empty prompt. Both at 1024 px are one window with no population; the VAE has 32 channels and 8 px
    per latent px."""
    distilled, base = meta_pipeline("flux2_klein_4b"), meta_pipeline("flux2_klein_base_4b")
    assert distilled.config.is_distilled and not base.config.is_distilled
    for pipe, steps, g in ((distilled, 4, 1.0), (base, 50, 4.0)):
        args, config = pipe.resolve_call(prompt="x", num_inference_steps=steps, guidance_scale=g)
        assert (args.height, args.width, args.window_size, config.population) == (1024, 1024, 128, 1)
        pipe._guidance_scale = 4.0
        assert pipe.do_classifier_free_guidance is (pipe is base)
    assert (base.vae_scale_factor, base._latent_channels()) == (8, 32)


def test_hunyuan_video15_plans_native_clip_windows_and_reads_its_guider():
    """HunyuanVideo 1.5 480p: 121 frames (31 latent) are one window, the parent's sampler; 481 frames are 7 windows
    of the native clip at stride 16; the default frame is 480 x 848 (16:9 at the 640 target); the guider's 6.0 is the
    CFG weight, and a call's guidance_scale overrides it."""
    pipe = meta_pipeline("hunyuan_video15_480p_t2v")
    args, config = pipe.resolve_call(prompt="x", num_frames=121)
    assert (args.window_frames, config.population, args.height, args.width) == (31, 1, 480, 848)
    rows = {(r["checkpoint"], r["size"].split(" ")[0], r["method"]): r for r in video_plans()}
    long = rows[("hunyuan_video15_480p_t2v", "481", "cdgs")]
    assert (long["window"], long["stride"], long["windows"]) == (31, 16, 7)
    assert guider_cfg(pipe.guider) == (True, 6.0) and guider_cfg(pipe.guider, 1.0) == (False, 1.0)


def test_the_unet_and_cogvideox_families_plan_at_their_real_sizes():
    """SD 2 base at 512x4608 px: a 64 x 576 latent, 64-px windows at stride 32 (17 windows); SDXL at 1024x4096 px:
    128-px windows at stride 64 (7); CogVideoX-5B at 349 frames: 88 latent frames, 13-frame windows at stride 7 (12).
    MultiDiffusion's count is windows x steps; the default's stays within 3x it."""
    plans = {(r["checkpoint"], r["method"]): r for r in panorama_plans()}
    for name, plan in (("sd2_base", (64, 32, 17)), ("sdxl_base", (128, 64, 7))):
        md, cdgs = plans[(name, "multidiffusion")], plans[(name, "cdgs")]
        assert (md["window"], md["stride"], md["windows"]) == plan
        assert sum(md["evaluations"].values()) == plan[2] * md["steps"]
        assert sum(cdgs["evaluations"].values()) <= 3 * sum(md["evaluations"].values())
    videos = {(r["checkpoint"], r["method"], r["size"].split()[0]): r for r in video_plans()}
    cog = videos[("cogvideox_5b", "multidiffusion", "349")]
    assert (cog["latent"].split("x")[0], cog["window"], cog["stride"], cog["windows"]) == ("88", 13, 7, 12)
    assert sum(cog["evaluations"].values()) == 12 * cog["steps"]
    cdgs = videos[("cogvideox_5b", "cdgs", "349")]
    assert sum(cdgs["evaluations"].values()) <= 3 * sum(cog["evaluations"].values())
    one = videos[("cogvideox_5b", "cdgs", "49")]
    assert one["evaluations"] == {"sample": one["steps"]}  # one native clip: the parent's sampler


def test_checkpoint_pipeline_builds_random_weights_on_a_device_with_overrides():
    pipe = checkpoint_pipeline("wan21_t2v_1_3b", device="cpu", transformer_overrides={"num_layers": 1})
    assert len(pipe.transformer.blocks) == 1 and pipe.transformer.device.type == "cpu"
    weight = next(pipe.transformer.blocks[0].parameters())
    assert torch.isfinite(weight).all() and weight.std() > 0  # diffusers' initialisation, not an empty tensor
    with pytest.raises(ValueError, match="`name` 'nope' must be one of|`name` must be one of"):
        checkpoint_pipeline("nope")
