"""The border where generated content meets a user's anchor, looked at, with the anchors held exactly (before) and
with ``anchor_blend`` (after), on the smooth worlds' exact demo models:

* panorama: the left 256 px of smooth-world panoramas whose left 128 px are a true window of the world held as the
  anchor (``image_position="left"``), each with its horizontal-gradient picture beneath (|d/dx| averaged over the
  colours, scaled to its maximum); the red mark is the anchor's border. One pair of rows per seed and blend.
* two photos (``--two-photos-out``): a 64 x 512 panorama whose left and right 128 px are true windows of two
  styles (one pair of rows) and of one style (the next pair), full width with |d/dx| and the borders marked; each
  drawn as the default grows the windows (from both photos, meeting in a moved window: ``window_order``,
  ``bridge_shift``) and, with ``--before``, as stop 47 did (from the first photo only, the last window flush against
  the second photo: that order patched in for the picture). ``--two-photos-width 1024 --two-styles-only``: two
  styles with room between them (docs/seams/two_photos_long.png).
* video (``--video-out``): a clip's first 13 frames held as ``video=`` and continued to 49; frames 5..24 side by side
  (the border after frame 12, red mark), each with its |d/dt| picture beneath (the difference to the frame before,
  scaled to the strip's maximum). One pair of rows per blend.

    python examples/anchor_border_crops.py [--out docs/seams/anchor_blend_panorama.png] [--seeds 0 10]
        [--blend 0 16] [--video-out docs/seams/anchor_blend_video.png] [--video-blend 0 4] [--held replace anchored]
        [--two-photos-out docs/seams/two_photos.png [--two-photos-seed 2] [--before] [--two-photos-width 512]
        [--two-styles-only]]

Offline, a few seconds on 2 CPU cores (``anchor_bench --variants smooth --anchor-blend PX FRAMES`` measures the
same settings over 20 seeds; docs/seams.md "Anchored borders").
"""

from __future__ import annotations

import argparse
import contextlib
from pathlib import Path
from unittest import mock

import numpy as np
import torch
from PIL import Image

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.anchor_bench import _panorama_crop, _video_clip
from cdgs_gen.eval.benchmarks.common import seeded_generators
from cdgs_gen.synthetic import PanoramaWorld, VideoWorld, load_demo_panorama, load_demo_video

RED = torch.tensor([1.0, 0.0, 0.0])[:, None, None]


def _gradient_picture(steps: torch.Tensor) -> torch.Tensor:
    """|differences| `(3, H, W')` as a grey picture scaled to its maximum."""
    grey = steps.abs().mean(0, keepdim=True).expand(3, -1, -1)
    return grey / grey.max().clamp(min=1e-12)


def _panorama(pipe, seed: int, config, images, positions, blend: int = 0, width: int = 512, crop: int | None = None):
    """A 64 x ``width`` panorama with ``images`` anchored at ``positions``, decoded `(3, 64, crop)` (its left part;
    all of it by default), and its |d/dx| picture."""
    out = pipe(
        "a wide landscape panorama",
        height=64,
        width=width,
        num_inference_steps=50,
        guidance_scale=1.0,
        output_type="latent",
        generator=seeded_generators(seed, config.population),
        search=config,
        image=images,
        image_position=positions,
        anchor_blend=blend,
    )
    decoded = ((pipe.vae.decode(out.images[:1].float()).sample[0] + 1) / 2).clamp(0, 1)[:, :, : crop or width]
    gradient = torch.nn.functional.pad(_gradient_picture(decoded[:, :, 1:] - decoded[:, :, :-1]), (0, 1))
    return decoded, gradient


def panorama_rows(pipe, world, seed: int, blend: int, held: str = "anchored") -> list[torch.Tensor]:
    """The crop and its gradient picture, `(3, 64, 256)` each, for one seed (the anchor's style cycles as in the
    benchmark), one ``anchor_blend`` and one ``held_positions``."""
    image = _panorama_crop(pipe, world, world.style_names()[seed % 4], seed)
    decoded, gradient = _panorama(pipe, seed, CDGSConfig(held_positions=held), [image], ["left"], blend, crop=256)
    marked = decoded.clone()
    marked[:, :4, 127:129] = RED
    if blend:  # the blend's inner edge
        marked[:, :4, 127 - blend : 129 - blend] = RED * 0.6
    return [marked, gradient]


def two_photo_rows(pipe, world, seed: int, same_style: bool, before: bool, width: int = 512) -> list[torch.Tensor]:
    """The whole panorama and its gradient picture, `(3, 64, width)` each, with true windows at both ends (two
    styles, or one with ``same_style``), as the default grows the windows or (``before``) as stop 47 did."""
    import cdgs_gen.sequential as sequential

    styles = world.style_names()
    images = [_panorama_crop(pipe, world, styles[seed % 4], seed)]
    images.append(_panorama_crop(pipe, world, styles[seed % 4 if same_style else (seed + 1) % 4], seed + 1000))
    stop47 = contextlib.ExitStack()
    if before:  # grown from the first photo only, no window moved
        first_only = lambda compositor, fixed: sequential._outward(  # noqa: E731
            compositor.plans[compositor.chain_axis],
            sequential._fixed_columns(compositor, fixed, whole=False),
            compositor.num_windows,
            sequential._first_run(torch.nonzero(sequential._fixed_columns(compositor, fixed, whole=False)).flatten()),
        )
        stop47.enter_context(mock.patch.object(sequential, "window_order", first_only))
        stop47.enter_context(mock.patch.object(sequential, "bridge_shift", lambda *args: 0))
    with stop47:
        decoded, gradient = _panorama(pipe, seed, CDGSConfig(), images, ["left", "right"], width=width)
    marked = decoded.clone()
    for border in (128, width - 128):
        marked[:, :4, border - 1 : border + 1] = RED
    return [marked, gradient]


def video_rows(pipe, world, seed: int, blend: int, held: str = "anchored") -> list[torch.Tensor]:
    """Frames 5..24 side by side `(3, 64, 20 * 64)` and their |d/dt| pictures, for one ``anchor_blend`` and one
    ``held_positions``."""
    clip = _video_clip(pipe, world, world.style_names()[seed % 4], seed)  # 13 frames
    config = CDGSConfig(held_positions=held)
    out = pipe(
        "a subject moving",
        video=clip,
        num_frames=49,
        num_inference_steps=50,
        guidance_scale=1.0,
        output_type="pt",
        generator=seeded_generators(seed, config.population),
        search=config,
        max_sequence_length=32,
        anchor_blend=blend,
    )
    frames = out.frames[0].float().clamp(0, 1)  # (49, 3, 64, 64)
    shown = frames[5:25]
    steps = _gradient_picture(torch.cat(list(frames[5:25] - frames[4:24]), -1))
    strip = torch.cat(list(shown), -1).clone()
    border = (13 - 5) * 64  # frame 13 is the first generated one
    strip[:, :8, border - 2 : border + 2] = RED
    return [strip, steps]


def _save(rows: list[torch.Tensor], out: Path, zoom: int) -> None:
    pixels = (torch.cat(rows, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).resize((pixels.shape[1] * zoom, pixels.shape[0] * zoom), Image.NEAREST).save(out)
    print(f"wrote {out}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out", type=Path, default=None,
        help="the one-photo rows (default docs/seams/anchor_blend_panorama.png; not drawn with only --two-photos-out)",
    )  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 10])
    parser.add_argument("--blend", type=int, nargs="+", default=[0, 16], help="anchor_blend values in px")
    parser.add_argument("--video-out", type=Path, default=None, help="also draw a continued clip here")
    parser.add_argument("--video-blend", type=int, nargs="+", default=[0, 4], help="anchor_blend values in frames")
    parser.add_argument("--video-seed", type=int, default=0)
    parser.add_argument("--two-photos-out", type=Path, default=None, help="also draw two photos at both ends here")
    parser.add_argument("--two-photos-seed", type=int, default=2)
    parser.add_argument("--before", action="store_true", help="two photos: also stop 47's order, above each row")
    parser.add_argument("--two-photos-width", type=int, default=512, help="two photos: the panorama's width in px")
    parser.add_argument("--two-styles-only", action="store_true", help="two photos: leave out the one-style rows")
    parser.add_argument(
        "--held", nargs="+", default=["anchored"], choices=["replace", "anchored"],
        help="held_positions values, one pair of rows each (replace: before stop 45)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    pipe = load_demo_panorama(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    world = PanoramaWorld().smooth()
    if args.out is not None or args.two_photos_out is None:
        cases = [(seed, blend, held) for seed in args.seeds for held in args.held for blend in args.blend]
        rows = [row for seed, blend, held in cases for row in panorama_rows(pipe, world, seed, blend, held)]
        _save(rows, args.out or Path("docs/seams/anchor_blend_panorama.png"), 3)
    if args.two_photos_out is not None:
        orders = [True, False] if args.before else [False]
        cases = [(same, before) for same in (False, True)[: 1 if args.two_styles_only else 2] for before in orders]
        seed, width = args.two_photos_seed, args.two_photos_width
        rows = [row for same, before in cases for row in two_photo_rows(pipe, world, seed, same, before, width)]
        _save(rows, args.two_photos_out, 2)
    if args.video_out is not None:
        video = load_demo_video(world="smooth")
        video.set_progress_bar_config(disable=True)
        subjects = VideoWorld().smooth()
        cases = [(blend, held) for held in args.held for blend in args.video_blend]
        rows = [row for blend, held in cases for row in video_rows(video, subjects, args.video_seed, blend, held)]
        _save(rows, args.video_out, 1)


if __name__ == "__main__":
    main()
