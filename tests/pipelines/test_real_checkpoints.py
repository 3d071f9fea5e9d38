"""The configurations of the checkpoints users load (their config.json values, as JSON fixtures in
``testing/checkpoints``), instantiated
without weights on the meta device: each pipeline accepts the checkpoint's own scheduler, and the sizes the pipelines
derive from the configs (windows, VAE factors, patch and rotary sizes) are the published ones.

The parameter counts pin the fixtures to the real architectures: a wrong block list or head size changes them.
"""

import pytest
import torch
from diffusers import (
    AutoencoderKL,
    AutoencoderKLCogVideoX,
    CogVideoXTransformer3DModel,
    UNet2DConditionModel,
)
from diffusers import schedulers as diffusers_schedulers

from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_panorama_xl import CDGSPanoramaXLPipeline
from cdgs_gen.testing import load_checkpoint_config


def _load(name: str) -> dict:
    # shipped with cdgs_gen.testing (the panorama benchmark builds SD 2 base from the same file)
    return load_checkpoint_config(name)


def _scheduler(config: dict):
    config = dict(config)
    cls = getattr(diffusers_schedulers, config.pop("_class_name"))
    return cls.from_config(config)


def _meta(cls, config: dict):
    config = {k: v for k, v in config.items() if not k.startswith("_")}
    with torch.device("meta"):
        return cls.from_config(config)


def _params(model) -> int:
    return sum(p.numel() for p in model.parameters())


# (fixture, pipeline, window px, UNet parameters in millions: the published counts, to within 0.5 %)
PANORAMA_CHECKPOINTS = [
    ("sd15", CDGSPanoramaPipeline, 512, 859.52),
    ("sd2_base", CDGSPanoramaPipeline, 512, 865.91),
    ("sd21_768", CDGSPanoramaPipeline, 768, 865.91),
    ("sdxl_base", CDGSPanoramaXLPipeline, 1024, 2567.46),
]


def _panorama_pipe(name, cls):
    ck = _load(name)
    unet = _meta(UNet2DConditionModel, ck["unet"])
    vae = _meta(AutoencoderKL, ck["vae"])
    scheduler = _scheduler(ck["scheduler"])
    common = dict(vae=vae, unet=unet, scheduler=scheduler, tokenizer=None, text_encoder=None)
    if cls is CDGSPanoramaXLPipeline:
        pipe = cls(**common, text_encoder_2=None, tokenizer_2=None, add_watermarker=False)
    else:
        pipe = cls(**common, safety_checker=None, feature_extractor=None, requires_safety_checker=False)
    return pipe, ck


@pytest.mark.parametrize("name,cls,window_px,unet_millions", PANORAMA_CHECKPOINTS)
def test_panorama_checkpoint_configs(name, cls, window_px, unet_millions, caplog):
    pipe, ck = _panorama_pipe(name, cls)
    assert _params(pipe.unet) / 1e6 == pytest.approx(unet_millions, rel=5e-3)
    assert pipe.vae_scale_factor == 8
    window = pipe.unet.config.sample_size
    assert window * pipe.vae_scale_factor == window_px
    # the call the README makes: one window high, 4.5 windows wide; checked without weights
    width = window_px * 9 // 2
    config = pipe.validate_call(prompt="a mountain range", height=window_px, width=width)
    assert config.method == "cdgs"
    latent_width = width // 8
    stride = window // 2
    assert (latent_width - window) % stride == 0  # stride window / 2 tiles 4.5 windows exactly: 8 windows
    assert (latent_width - window) // stride + 1 == 8
    # the scheduler the pipeline runs with keeps the checkpoint's noise schedule and parametrisation
    sched = pipe.scheduler
    original = ck["scheduler"]
    if original["_class_name"] == "PNDMScheduler":
        assert type(sched).__name__ == "DDIMScheduler"
        assert "PNDMScheduler is not supported" in caplog.text
    else:
        assert type(sched).__name__ == original["_class_name"]
    for key in ("beta_start", "beta_end", "beta_schedule", "num_train_timesteps", "steps_offset"):
        assert sched.config[key] == original[key], key
    assert sched.config.prediction_type == original.get("prediction_type", "epsilon")
    assert sched.config.get("clip_sample", False) is False


def test_sd21_is_v_prediction_and_sdxl_has_text_time_conditioning():
    assert _load("sd21_768")["scheduler"]["prediction_type"] == "v_prediction"
    pipe, _ = _panorama_pipe("sdxl_base", CDGSPanoramaXLPipeline)
    # SDXL's added conditioning: 6 time ids of 256 + the 1280-d pooled text embedding = 2816
    unet = pipe.unet.config
    assert unet.addition_time_embed_dim * 6 + 1280 == unet.projection_class_embeddings_input_dim
    assert pipe.vae.config.scaling_factor == pytest.approx(0.13025)


# (fixture, transformer parameters in billions (+-3 %), native latent frames, latent frames for 349 pixel frames)
VIDEO_CHECKPOINTS = [
    ("cogvideox_2b", 1.69, 13, 88),
    ("cogvideox_5b", 5.57, 13, 88),
    ("cogvideox15_5b", 5.57, 22, 88),
]


def _video_pipe(name):
    ck = _load(name)
    transformer = _meta(CogVideoXTransformer3DModel, ck["transformer"])
    vae = _meta(AutoencoderKLCogVideoX, ck["vae"])
    scheduler = _scheduler(ck["scheduler"])
    pipe = CDGSLongVideoPipeline(
        tokenizer=None, text_encoder=None, vae=vae, transformer=transformer, scheduler=scheduler
    )
    return pipe, ck


@pytest.mark.parametrize("name,billions,native,latent_349", VIDEO_CHECKPOINTS)
def test_video_checkpoint_configs(name, billions, native, latent_349):
    pipe, ck = _video_pipe(name)
    assert _params(pipe.transformer) / 1e9 == pytest.approx(billions, rel=3e-2)
    assert pipe.vae_scale_factor_spatial == 8
    assert pipe.vae_scale_factor_temporal == 4
    assert pipe.native_latent_frames() == native
    assert (349 - 1) // 4 + 1 == latent_349
    height, width = (480, 720) if name != "cogvideox15_5b" else (768, 1360)
    config = pipe.validate_call(prompt="a fox running", height=height, width=width, num_frames=349)
    assert config.method == "cdgs"
    assert type(pipe.scheduler).__name__ == ck["scheduler"]["_class_name"]  # a supported scheduler is kept
    t = pipe.transformer.config
    if t.use_rotary_positional_embeddings:
        cos, sin = pipe._prepare_rotary_positional_embeddings(height, width, native, torch.device("cpu"))
        p_t = t.patch_size_t or 1
        tokens = (native // p_t) * (height // 8 // t.patch_size) * (width // 8 // t.patch_size)
        assert cos.shape == sin.shape == (tokens, t.attention_head_dim)
    else:
        assert name == "cogvideox_2b"  # sin-cos positions, recomputed per window by the patch embedding


def test_the_zero_terminal_snr_video_schedule_scores_without_dividing_by_zero():
    """CogVideoX's own scheduler (rescale_betas_zero_snr: abar = 0 at t = 999) with inversion_fraction = 1.0 scores
    candidates (the pruner skips levels with no signal) instead of raising ZeroDivisionError."""
    from cdgs_gen import CDGSConfig, ResamplingScheduler, WindowCompositor, plan_windows, score_candidates

    scheduler = _scheduler(_load("cogvideox_2b")["scheduler"])
    scheduler.set_timesteps(10)
    assert float(scheduler.alphas_cumprod[999]) == 0.0
    wrapped = ResamplingScheduler(scheduler)
    config = CDGSConfig(inversion_fraction=1.0, inversion_steps=None)
    compositor = WindowCompositor({1: plan_windows(6, 3, 3)})
    predict = lambda w, t, rows: 0.1 * w  # noqa: E731
    scores = score_candidates(predict, torch.randn(2, 6), wrapped, compositor, config)
    assert torch.isfinite(scores).all()
