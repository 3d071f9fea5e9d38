"""How far information travels along a composed panorama: the reach of an anchored window's style.

    python -m cdgs_gen.eval.benchmarks.propagation_bench [--seeds 8] [--width 2048]

The first window of a 64 x ``width`` demo panorama (31 windows at 2048 px) is held at a clean crop of one style
(the core's anchors, matched noise), the prompt names no style, and the rest is generated in parallel by composition
with U resampling iterations at every step (constant schedule), with and without the global view, and in sequence.
The *reach* is how many consecutive windows from the anchor the checker finds in the anchor's style; it is printed
with the resampling iterations spent per step, so it reads as windows of propagation per iteration.
"""

from __future__ import annotations

import numpy as np
import torch
from diffusers import DDIMScheduler
from tqdm.auto import tqdm

from cdgs_gen import (
    Anchors,
    CDGSConfig,
    ResamplingScheduler,
    SearchHooks,
    WindowCompositor,
    guided_search,
    plan_windows,
)
from cdgs_gen.eval.benchmarks.common import benchmark_parser
from cdgs_gen.synthetic import PanoramaWorld, check_coherence, load_demo_panorama, nll_threshold


def reach(styles: list[str], anchor: str) -> int:
    count = 0
    for style in styles:
        if style != anchor:
            break
        count += 1
    return count


def main(argv=None) -> dict:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--width", type=int, default=2048)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--style", default="night")
    args = parser.parse_args(argv)
    pipe = load_demo_panorama()
    world = PanoramaWorld()
    threshold = nll_threshold(world, 16) + 0.5
    cond = pipe.encode_prompt("a wide landscape panorama", "cpu", 1, False)[0]

    def predict(windows, t, rows):
        return pipe.unet(windows, t, encoder_hidden_states=cond.expand(windows.shape[0], -1, -1)).sample

    length = args.width // 8
    plan = plan_windows(length, 16, 8)
    crop = world.sample(args.style, 16, 1, torch.Generator().manual_seed(7)).float()
    values = torch.zeros(1, 3, 8, length)
    values[..., :16] = crop
    mask = torch.zeros(1, 1, 1, length, dtype=torch.bool)
    mask[..., :16] = True
    settings = {
        "composition, U=1": CDGSConfig(method="multidiffusion", num_candidates=1),
        "composition, U=2": CDGSConfig(
            method="resample", num_candidates=1, max_resample=2, resample_schedule="constant"
        ),
        "composition, U=5": CDGSConfig(
            method="resample", num_candidates=1, max_resample=5, resample_schedule="constant"
        ),
        "composition, U=10": CDGSConfig(
            method="resample", num_candidates=1, max_resample=10, resample_schedule="constant"
        ),
        "composition + global view (to 0.5), U=1": CDGSConfig(
            method="multidiffusion", num_candidates=1, global_view_end=0.5
        ),
        "sequential, U=1": CDGSConfig(method="sequential", num_candidates=1),
    }
    rows = {}
    for name, config in tqdm(settings.items(), desc="propagation"):
        reaches, coherent = [], []
        for seed in range(args.seeds):
            scheduler = DDIMScheduler.from_config(pipe.scheduler.config)
            scheduler.set_timesteps(args.steps)
            gen = torch.Generator().manual_seed(seed)
            noise = torch.randn(1, 3, 8, length, generator=gen)
            compositor = WindowCompositor({3: plan})
            result = guided_search(
                predict,
                noise,
                ResamplingScheduler(scheduler),
                compositor,
                config,
                generator=gen,
                anchors=Anchors(mask=mask, values=values),
                hooks=SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True)),
            )
            report = check_coherence(world, result.latents[0].double(), 2, 16, 8, threshold)
            reaches.append(reach(report.styles, args.style))
            coherent.append(report.coherent)
            nfe = result.stats.window_evals
        u = config.effective_max_resample
        rows[name] = {"reach": float(np.mean(reaches)), "coherent": float(np.mean(coherent)), "u": u, "nfe": nfe}
    print(
        f"\nreach of an anchored '{args.style}' window along a {args.width}-px panorama ({plan.num_windows} windows)"
    )
    print(f"{'setting':<42}{'reach (windows)':>16}{'coherent':>10}{'U':>4}{'NFE':>8}")
    for name, r in rows.items():
        print(f"{name:<42}{r['reach']:>16.1f}{r['coherent']:>10.2f}{r['u']:>4}{r['nfe']:>8}")
    return rows


if __name__ == "__main__":
    main()
