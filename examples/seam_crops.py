"""Seams, looked at. First figure: a crop across window boundaries of a smooth-world panorama: the default (with its
harmonisation pass) beside the previous default (the same search, no pass), and the horizontal-gradient picture of
each, where a seam is a bright vertical band at a window boundary (the red marks, every window stride).

Second figure (``overview.png`` beside it): whole 1024-px panoramas of the smooth world, with the exact model and
with the trained UNet, each by the default, the previous default and multidiffusion.

    python examples/seam_crops.py [--out docs/seams/seam_crops.png] [--seed 0]

Offline, on the smooth panorama world's demo models (``load_demo_panorama(world="smooth")``, ``trained=True``), about
40 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw

from cdgs_gen import CDGSConfig
from cdgs_gen.synthetic import load_demo_panorama


def generate(pipe, config: CDGSConfig, seed: int) -> torch.Tensor:
    gens = [torch.Generator().manual_seed(seed * 100 + k) for k in range(config.population)]
    out = pipe(
        "a wide landscape panorama",
        height=64,
        width=1024,
        num_inference_steps=50,
        guidance_scale=1.0,
        generator=gens,
        search=config,
        output_type="pt",
    )
    return out.images[0]  # (3, 64, 1024) in [0, 1]


GAIN = 100.0


def overview(path: Path, seed: int) -> None:
    """Labelled rows: exact / trained model x default / previous default / multidiffusion."""
    configs = {
        "default": CDGSConfig.panorama(),
        "previous default": CDGSConfig.panorama(harmonize_from=1.0),
        "multidiffusion": CDGSConfig(method="multidiffusion", num_candidates=1),
    }
    rows = []
    for trained in (False, True):
        pipe = load_demo_panorama(world="smooth", trained=trained)
        pipe.set_progress_bar_config(disable=True)
        for name, config in configs.items():
            image = generate(pipe, config, seed)
            label = f"{'trained UNet' if trained else 'exact model'}: {name}"
            rows.append((label, Image.fromarray((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))))
    canvas = Image.new("RGB", (1024, len(rows) * (64 + 16)), "white")
    draw = ImageDraw.Draw(canvas)
    for k, (label, picture) in enumerate(rows):
        draw.text((4, k * 80 + 2), label, fill="black")
        canvas.paste(picture, (0, k * 80 + 16))
    canvas.save(path)
    print(f"wrote {path}")


def gradient_picture(image: torch.Tensor, gain: float) -> np.ndarray:
    """|d/dx| of the image (mean over channels), amplified, as 8-bit grey."""
    grad = image.diff(dim=-1).abs().mean(0)
    return (grad * gain).clamp(0, 1).mul(255).byte().numpy()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/seams/seam_crops.png"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--crop", type=int, nargs=2, default=(320, 704), help="pixel columns of the crop")
    args = parser.parse_args(argv)
    pipe = load_demo_panorama(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    rows = {
        "default (harmonised)": generate(pipe, CDGSConfig.panorama(), args.seed),
        "previous default (no harmonisation)": generate(pipe, CDGSConfig.panorama(harmonize_from=1.0), args.seed),
    }
    lo, hi = args.crop
    scale = 2
    tiles = []
    for name, image in rows.items():
        crop = image[:, :, lo:hi]
        picture = (crop.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        grad = gradient_picture(crop, gain=GAIN)
        tiles.append((name, Image.fromarray(picture), Image.fromarray(grad).convert("RGB")))
    width, height = (hi - lo) * scale, 64 * scale
    canvas = Image.new("RGB", (width, 4 * (height + 18)), "white")
    draw = ImageDraw.Draw(canvas)
    y = 0
    stride_px = 64  # the plan's window stride (8 latent columns)
    for name, picture, grad in tiles:
        for label, tile in ((name, picture), (f"{name}: |d/dx| x{GAIN:.0f}", grad)):
            draw.text((4, y + 3), label, fill="black")
            canvas.paste(tile.resize((width, height), Image.NEAREST), (0, y + 16))
            for x in range(-lo % stride_px, hi - lo, stride_px):  # window boundaries inside the crop
                draw.rectangle((x * scale - 1, y + 16, x * scale + 1, y + 16 + 10), fill="red")
            y += height + 18
    args.out.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(args.out)
    print(f"wrote {args.out}")
    overview(args.out.parent / "overview.png", args.seed + 7)


if __name__ == "__main__":
    main()
