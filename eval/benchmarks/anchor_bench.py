"""Anchored generation on the synthetic worlds (ground truth): is the rest generated in the anchor's style?

    python -m cdgs_gen.eval.benchmarks.anchor_bench [--seeds 20] [--out runs/anchor] [--quick]
        [--variants default smooth smooth-trained]

Through the real pipelines and the demo models, with the multimodal prompt (it names no style, so only the anchor
can choose one), the defaults of each method, and the world's exact likelihood as the judge:

* ``one anchor``: a clean crop of one style (a world sample of one window, decoded to pixels as a user's image
  would be) at the left edge of a 64 x 512 panorama, or the first 13 frames (4 latent frames) of a 49-frame video;
  success = every window in distribution and in the anchor's style. The styles cycle over the seeds.
* ``two anchors``: one-window crops of two different styles at both ends (panorama: left and right edge; video: the
  first 13 frames as ``video=`` and the last window of another subject's clip as four ``keyframes`` at frames
  36..48); success = at most one style switch, and every window in distribution except the ones that straddle it
  (a window that holds a transition mixes two styles, which no single-style window of this world does). Switches
  and the worst window's NLL are reported beside it.
* the anchored region itself: the maximum latent difference to the encoded image (0 = exact), the PSNR of the
  decoded region against ``vae.decode(vae.encode(image))``, and the seam: the mean absolute jump between the pixel
  columns across the anchor's border against the mean jump between neighbouring columns elsewhere; and the length
  benchmark's seam measure at the anchor's border (decoded difference energy at that one gap over elsewhere, pooled
  over the seeds, :meth:`~cdgs_gen.eval.benchmarks.world_grid.Runner.seam`), beside the same measure on the
  world's own samples at the same gap (about 1): panorama and video alike.

``--variants`` runs the worlds the length benchmark runs: today's (``default``), the smooth worlds' exact models
(``smooth``) and the networks trained on the smooth worlds (``smooth-trained``), where a seam at the border is
costliest and a trained network's continuation least exact.

Methods: ``cdgs`` (the package default), ``multidiffusion`` and ``sequential``, one batched call per method and
setting. Writes results.json and results.md.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, seeded_generators
from cdgs_gen.eval.benchmarks.world_grid import VARIANTS, WORLDS, Runner
from cdgs_gen.pipelines.panorama_body import vae_encode
from cdgs_gen.synthetic import check_coherence

METHODS = {
    "cdgs": lambda world: CDGSConfig.panorama() if world == "panorama" else CDGSConfig.video(),
    "multidiffusion": lambda world: CDGSConfig(method="multidiffusion", num_candidates=1),
    "sequential": lambda world: CDGSConfig(method="sequential", num_candidates=1),
}


def _panorama_crop(pipe, world, style: str, seed: int) -> torch.Tensor:
    """A one-window scene of ``style`` as pixels `(3, 64, 128)` in [0, 1]."""
    z = world.sample(style, WORLDS["panorama"]["window"], generator=torch.Generator().manual_seed(10_000 + seed))
    return ((pipe.vae.decode(z.float()).sample[0] + 1) / 2).clamp(0, 1)


def _video_clip(pipe, world, subject: str, seed: int) -> torch.Tensor:
    """The first window of a clip of ``subject`` as pixel frames `(13, 3, 64, 64)` in [0, 1]."""
    z = world.sample(subject, WORLDS["video"]["window"], generator=torch.Generator().manual_seed(10_000 + seed))
    video = pipe.vae.decode(z.float().permute(0, 2, 1, 3, 4)).sample[0].permute(1, 0, 2, 3)
    return ((video + 1) / 2).clamp(0, 1)


def _one_transition(report, window: int, stride: int) -> bool:
    """At most one style switch, and the out-of-distribution windows all straddle it (within window / stride)."""
    bad = [k for k, ood in enumerate(report.out_of_distribution) if ood]
    if report.switches > 1:
        return False
    if report.switches == 0:
        return not bad
    switch = next(k for k, (a, b) in enumerate(zip(report.styles, report.styles[1:])) if a != b)
    reach = -(-window // stride)
    return all(switch - reach < k <= switch + reach for k in bad)


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a - b) ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(1 / mse)


def anchor_seam(runner: Runner, name: str, variant: str, latents: list[torch.Tensor], gap: int) -> dict:
    """The seam measure at the anchor's border (latent position ``gap``) on the outputs, and on as many of the
    world's own samples of the same length (the reference, about 1)."""
    pipe, world = runner.world(name, variant)[:2]
    stride = WORLDS[name]["stride"]
    length = latents[0].shape[-1] if name == "panorama" else latents[0].shape[0]
    gen = torch.Generator().manual_seed(3)
    styles = world.style_names()
    own = torch.cat([world.sample(styles[k % len(styles)], length, 1, gen) for k in range(len(latents))]).float()
    return {
        "anchor_seam": runner.seam(name, pipe, torch.stack(latents), stride, gaps=[gap]),
        "anchor_seam_world": runner.seam(name, pipe, own, stride, gaps=[gap]),
    }


def run_panorama(runner: Runner, method: str, seeds: int, two: bool, variant: str = "default") -> dict:
    pipe, world, threshold = runner.world("panorama", variant)[:3]
    spec = WORLDS["panorama"]
    styles = world.style_names()
    config = METHODS[method]("panorama")
    b = config.population
    successes, switches, worst, exact, psnr, seam_ratio, latents = [], [], [], [], [], [], []
    start = time.perf_counter()
    nfe = 0.0
    for s in range(seeds):
        style = styles[s % len(styles)]
        images = [_panorama_crop(pipe, world, style, s)]
        positions = ["left"]
        if two:
            other = styles[(s + 1 + s // len(styles)) % len(styles)]
            if other == style:
                other = styles[(s + 1) % len(styles)]
            images.append(_panorama_crop(pipe, world, other, s + 1000))
            positions.append("right")
        generators = seeded_generators(s, b)
        out = pipe(
            spec["prompt"],
            height=64,
            width=512,
            num_inference_steps=spec["steps"],
            guidance_scale=1.0,
            output_type="latent",
            generator=generators,
            search=config,
            image=images,
            image_position=positions,
        )
        nfe += sum(out.window_evaluations.values())
        latent = out.images[0].double().cpu()
        latents.append(latent)
        report = check_coherence(world, latent, 2, spec["window"], spec["stride"], threshold)
        in_dist = not any(report.out_of_distribution)
        if two:
            successes.append(_one_transition(report, spec["window"], spec["stride"]))
        else:
            successes.append(in_dist and all(st == style for st in report.styles))
        switches.append(report.switches)
        worst.append(report.worst_nll)
        encoded = vae_encode(pipe.vae, images[0][None] * 2 - 1)[0].double()
        exact.append(float((latent[:, :, : encoded.shape[-1]] - encoded).abs().max()))
        decoded = ((pipe.vae.decode(out.images[:1].float()).sample[0] + 1) / 2).clamp(0, 1)
        round_trip = ((pipe.vae.decode(encoded[None].float()).sample[0] + 1) / 2).clamp(0, 1)
        width = images[0].shape[-1]
        psnr.append(_psnr(decoded[:, :, :width], round_trip))
        jumps = (decoded[:, :, 1:] - decoded[:, :, :-1]).abs().mean(dim=(0, 1))  # (W - 1,) column jumps
        border = float(jumps[width - 1])
        elsewhere = float(torch.cat([jumps[: width - 1], jumps[width:]]).mean())
        seam_ratio.append(border / max(elsewhere, 1e-12))
    return {
        "success": float(np.mean(successes)),
        "switches": float(np.mean(switches)),
        "worst_nll": float(np.mean(worst)),
        "anchor_max_latent_error": float(np.max(exact)),
        "anchor_psnr_db": float(np.mean(psnr)),
        "seam_jump_ratio": float(np.mean(seam_ratio)),
        **anchor_seam(runner, "panorama", variant, latents, spec["window"]),
        "nfe": nfe / seeds,
        "seconds": (time.perf_counter() - start) / seeds,
        "seeds": seeds,
    }


def run_video(runner: Runner, method: str, seeds: int, two: bool = False, variant: str = "default") -> dict:
    pipe, world, threshold = runner.world("video", variant)[:3]
    spec = WORLDS["video"]
    subjects = world.style_names()
    config = METHODS[method]("video")
    b = config.population
    successes, switches, worst, exact, latents = [], [], [], [], []
    start = time.perf_counter()
    nfe = 0.0
    for s in range(seeds):
        subject = subjects[s % len(subjects)]
        clip = _video_clip(pipe, world, subject, s)
        keyframes = None
        if two:
            other = _video_clip(pipe, world, subjects[(s + 1) % len(subjects)], s + 1000)
            keyframes = {36 + 4 * j: other[4 * j] for j in range(4)}  # latents 9..12: the other clip's latents
        generators = seeded_generators(s, b)
        out = pipe(
            spec["prompt"],
            num_frames=49,
            num_inference_steps=spec["steps"],
            guidance_scale=1.0,
            output_type="latent",
            generator=generators,
            search=config,
            video=clip,
            keyframes=keyframes,
            max_sequence_length=32,
        )
        nfe += sum(out.window_evaluations.values())
        latent = out.frames[0].double().cpu()
        latents.append(latent)
        report = check_coherence(world, latent, 0, spec["window"], spec["stride"], threshold)
        if two:
            successes.append(_one_transition(report, spec["window"], spec["stride"]))
        else:
            successes.append(not any(report.out_of_distribution) and all(st == subject for st in report.styles))
        switches.append(report.switches)
        worst.append(report.worst_nll)
        encoded = pipe.vae.encode((clip * 2 - 1).permute(1, 0, 2, 3)[None]).latent_dist.mode()[0].permute(1, 0, 2, 3)
        exact.append(float((latent[: encoded.shape[0]] - encoded.double()).abs().max()))
    return {
        "success": float(np.mean(successes)),
        "switches": float(np.mean(switches)),
        "worst_nll": float(np.mean(worst)),
        "anchor_max_latent_error": float(np.max(exact)),
        **anchor_seam(runner, "video", variant, latents, spec["window"]),
        "nfe": nfe / seeds,
        "seconds": (time.perf_counter() - start) / seeds,
        "seeds": seeds,
    }


def main(argv: list[str] | None = None) -> int:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("runs/anchor"))
    parser.add_argument("--quick", action="store_true", help="4 seeds, for a smoke run")
    parser.add_argument("--variants", nargs="+", default=["default"], choices=list(VARIANTS))
    args = parser.parse_args(argv)
    seeds = 4 if args.quick else args.seeds
    runner = Runner()
    results: dict = {}
    for variant in args.variants:
        prefix = "" if variant == "default" else f"{variant} world, "
        settings = {
            "panorama: one anchor (left)": lambda m: run_panorama(runner, m, seeds, two=False, variant=variant),
            "panorama: two anchors (both ends)": lambda m: run_panorama(runner, m, seeds, two=True, variant=variant),
            "video: first clip": lambda m: run_video(runner, m, seeds, variant=variant),
            "video: first clip and last clip": lambda m: run_video(runner, m, seeds, two=True, variant=variant),
        }
        for setting, run in settings.items():
            results[prefix + setting] = {method: run(method) for method in METHODS}
        print(variant, "done", flush=True)
    variants = "" if args.variants == ["default"] else " --variants " + " ".join(args.variants)
    lines = [f"Command: `python -m cdgs_gen.eval.benchmarks.anchor_bench --seeds {seeds}{variants}`", ""]
    for setting, rows in results.items():
        first = next(iter(rows.values()))
        lines += [
            f"### {setting}",
            "",
            f"The world's own samples' seam at the same gap: {first['anchor_seam_world']:.2f}.",
            "",
            "| method | success | switches | worst NLL | anchor max latent error | anchor PSNR (dB) | seam jump ratio "
            "| seam at the border | NFE | s / sample |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for method, r in rows.items():
            psnr = f"{r['anchor_psnr_db']:.1f}" if "anchor_psnr_db" in r else "-"
            seam = f"{r['seam_jump_ratio']:.2f}" if "seam_jump_ratio" in r else "-"
            lines.append(
                f"| {method} | {r['success']:.2f} | {r['switches']:.2f} | {r['worst_nll']:.2f} | "
                f"{r['anchor_max_latent_error']:.1e} | {psnr} | {seam} | {r['anchor_seam']:.2f} | {r['nfe']:.0f} | "
                f"{r['seconds']:.2f} |"
            )
        lines.append("")
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    (args.out / "results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
