"""Fits the bundled demo models to the synthetic worlds and saves them as diffusers pipelines.

    python -m cdgs_gen.synthetic.fit_demo_models [--out synthetic/demo_models] [--crops 8000] [--seed 0]

Closed form over training crops: for every style, ``--crops`` windows are cut at random places from long samples
of the world (each a plausible crop of one scene of one style); the window model of that style is the Gaussian
with their empirical mean and covariance (plus 1e-5 on the diagonal). The prompt side is a character-level
tokenizer and a text encoder that marks the style words. Seeded: the same command writes the same weights.

It is part of the synthetic layer (it builds the demo pipelines from the worlds); the tokenizers and schedulers come
from :mod:`cdgs_gen.testing`, the layer below.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

import cdgs_gen.synthetic
from cdgs_gen.synthetic.worlds import PanoramaWorld, VideoWorld

PANORAMA_WINDOW = 16  # latent columns = 128 px
VIDEO_WINDOW_FRAMES = 4  # latent frames = 13 pixel frames
DEFAULT_OUT = Path(cdgs_gen.synthetic.__file__).parent / "demo_models"


def empirical_moments(crops: torch.Tensor, ridge: float = 1e-5):
    x = crops.reshape(crops.shape[0], -1).double()
    mean = x.mean(0)
    centred = x - mean
    cov = centred.T @ centred / (x.shape[0] - 1)
    return mean, cov + ridge * torch.eye(x.shape[1], dtype=torch.float64)


def panorama_crops(world: PanoramaWorld, style: str, count: int, generator, scene_width: int = 64):
    scenes = world.sample(style, scene_width, count // 8, generator)
    starts = torch.randint(0, scene_width - PANORAMA_WINDOW + 1, (scenes.shape[0], 8), generator=generator)
    return torch.stack([scenes[i, :, :, s : s + PANORAMA_WINDOW] for i in range(scenes.shape[0]) for s in starts[i]])


def video_crops(world: VideoWorld, style: str, count: int, generator, clip_frames: int = 16):
    clips = world.sample(style, clip_frames, count // 8, generator)
    starts = torch.randint(0, clip_frames - VIDEO_WINDOW_FRAMES + 1, (clips.shape[0], 8), generator=generator)
    return torch.stack([clips[i, s : s + VIDEO_WINDOW_FRAMES] for i in range(clips.shape[0]) for s in starts[i]])


def _style_token_ids(tokenizer, names) -> list[list[int]]:
    return [tokenizer(name, add_special_tokens=False).input_ids for name in names]


def _moments(world, window: int, crops_of, crops: int, generator, exact: bool) -> list:
    if exact:  # the world's own window Gaussians: the model is the exact score of the world
        return [world.window_moments(s, window) for s in world.style_names()]
    return [empirical_moments(crops_of(world, s, crops, generator)) for s in world.style_names()]


def build_panorama_pipeline(crops: int = 8000, seed: int = 0, world: PanoramaWorld | None = None, exact: bool = False):
    """The demo panorama pipeline fitted to ``world`` (default: today's :class:`PanoramaWorld`) from ``crops``
    training crops per style, or with ``exact=True`` from the world's own window moments (no crops, no seed)."""
    from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
    from cdgs_gen.synthetic.models import DemoAutoencoder, DemoPanoramaUNet, DemoTextEncoder
    from cdgs_gen.testing.tiny_components import build_clip_tokenizer, sd_ddim_scheduler

    world = world or PanoramaWorld()
    generator = torch.Generator().manual_seed(seed)
    names = world.style_names()
    moments = _moments(world, PANORAMA_WINDOW, panorama_crops, crops, generator, exact)
    # a smooth world's floor (std 0.004) is below the noise SD's DDIM leaves at its last level: end at the clean level
    scheduler = sd_ddim_scheduler(set_alpha_to_one=world.is_smooth)
    unet = DemoPanoramaUNet(
        num_styles=len(names), sample_size=PANORAMA_WINDOW, window_height=world.height, style_names=tuple(names)
    )
    unet.set_mixture(
        torch.stack([m for m, _ in moments]).float(), torch.stack([c for _, c in moments]), scheduler.alphas_cumprod
    )
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        tokenizer = build_clip_tokenizer(Path(tmp))
    tokenizer.model_max_length = 32
    text_encoder = DemoTextEncoder(
        style_token_ids=tuple(map(tuple, _style_token_ids(tokenizer, names))), hidden_size=len(names)
    )
    return CDGSPanoramaPipeline(
        vae=DemoAutoencoder(),
        text_encoder=text_encoder,
        tokenizer=tokenizer,
        unet=unet,
        scheduler=scheduler,
        safety_checker=None,
        feature_extractor=None,
        image_encoder=None,
        requires_safety_checker=False,
    )


def build_video_pipeline(crops: int = 8000, seed: int = 0, world: VideoWorld | None = None, exact: bool = False):
    """The demo video pipeline fitted to ``world`` (default: today's :class:`VideoWorld`), as
    :func:`build_panorama_pipeline`."""
    from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
    from cdgs_gen.synthetic.models import DemoTextEncoder, DemoVideoAutoencoder, DemoVideoTransformer
    from cdgs_gen.testing.tiny_components import build_t5_tokenizer, cogvideox_2b_scheduler

    world = world or VideoWorld()
    generator = torch.Generator().manual_seed(seed + 1)
    names = world.style_names()
    moments = _moments(world, VIDEO_WINDOW_FRAMES, video_crops, crops, generator, exact)
    scheduler = cogvideox_2b_scheduler()
    transformer = DemoVideoTransformer(
        num_styles=len(names),
        sample_frames=4 * (VIDEO_WINDOW_FRAMES - 1) + 1,
        sample_height=world.size,
        sample_width=world.size,
        style_names=tuple(names),
    )
    transformer.set_mixture(
        torch.stack([m for m, _ in moments]).float(), torch.stack([c for _, c in moments]), scheduler.alphas_cumprod
    )
    tokenizer = build_t5_tokenizer(max_length=32)
    text_encoder = DemoTextEncoder(
        style_token_ids=tuple(map(tuple, _style_token_ids(tokenizer, names))), hidden_size=len(names)
    )
    return CDGSLongVideoPipeline(
        tokenizer=tokenizer,
        text_encoder=text_encoder,
        vae=DemoVideoAutoencoder(),
        transformer=transformer,
        scheduler=scheduler,
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--crops", type=int, default=8000, help="training crops per style (default 8000)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.crops < 16:
        parser.error(f"--crops must be >= 16, got {args.crops}")
    for name, build in (("panorama", build_panorama_pipeline), ("video", build_video_pipeline)):
        pipe = build(args.crops, args.seed)
        pipe.save_pretrained(args.out / name)
        size = sum(f.stat().st_size for f in (args.out / name).rglob("*") if f.is_file())
        print(f"{name}: {args.out / name} ({size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()
