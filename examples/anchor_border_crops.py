"""The border where a panorama continues a photo, looked at: the left 256 px of two smooth-world panoramas whose
left 128 px are a true window of the world held as the anchor (``image_position="left"``), by the default, each with
its horizontal-gradient picture beneath (|d/dx| averaged over the colours, scaled to its maximum). The red mark is
the anchor's border. Seed 0 keeps every crop across the border in distribution; seed 10 is one of the four in twenty
that do not (``anchor_bench --variants smooth``, docs/seams.md "Anchored borders").

    python examples/anchor_border_crops.py [--out docs/seams/anchor_border_stop40.png] [--seeds 0 10]

Offline, on the smooth panorama world's exact demo model, a few seconds on 2 CPU cores.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.anchor_bench import _panorama_crop
from cdgs_gen.eval.benchmarks.common import seeded_generators
from cdgs_gen.synthetic import PanoramaWorld, load_demo_panorama


def border_rows(pipe, world, seed: int) -> list[torch.Tensor]:
    """The crop and its gradient picture, `(3, 64, 256)` each, for one seed (the anchor's style cycles as in the
    benchmark)."""
    image = _panorama_crop(pipe, world, world.style_names()[seed % 4], seed)
    config = CDGSConfig()
    out = pipe(
        "a wide landscape panorama",
        height=64,
        width=512,
        num_inference_steps=50,
        guidance_scale=1.0,
        output_type="latent",
        generator=seeded_generators(seed, config.population),
        search=config,
        image=[image],
        image_position=["left"],
    )
    decoded = ((pipe.vae.decode(out.images[:1].float()).sample[0] + 1) / 2).clamp(0, 1)[:, :, :256]
    gradient = (decoded[:, :, 1:] - decoded[:, :, :-1]).abs().mean(0, keepdim=True).expand(3, -1, -1)
    gradient = torch.nn.functional.pad(gradient / gradient.max(), (0, 1))
    marked = decoded.clone()
    marked[:, :4, 127:129] = torch.tensor([1.0, 0.0, 0.0])[:, None, None]
    return [marked, gradient]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/seams/anchor_border_stop40.png"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 10])
    args = parser.parse_args(argv)
    pipe = load_demo_panorama(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    world = PanoramaWorld().smooth()
    rows = [row for seed in args.seeds for row in border_rows(pipe, world, seed)]
    pixels = (torch.cat(rows, 1).permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).resize((pixels.shape[1] * 3, pixels.shape[0] * 3), Image.NEAREST).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
