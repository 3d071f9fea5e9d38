"""Ground-truth benchmark for mode averaging on the synthetic worlds, through the real pipelines and demo models.

    python -m cdgs_gen.eval.benchmarks.synthetic_bench [--seeds 20] [--out runs/synthetic] [--quick]

For each world (panorama: 64 x 512 px, 7 windows; video: 49 frames = 13 latent frames, 5 windows) and each method —
multidiffusion, resample, cdgs, syncdiffusion (panorama) and best-of-N multidiffusion at (about) the model
evaluations of cdgs, selected by the same final curvature score — over ``--seeds`` seeds and two prompts (one that
names no style: the multimodal case, and one styled), the world's exact likelihood judges every window:

* coherence rate: one style throughout and every window in distribution;
* mean / worst window in-distribution error: negative log-likelihood per value under the best style (nats);
* switches: style changes between consecutive windows;
* NFE (window evaluations per sample, a CFG pair counting once) and wall seconds per sample, with ratios to
  multidiffusion, all measured in one run.

Plus a sweep of num_candidates and U_T for cdgs on the multimodal panorama prompt (the paper's scaling figure).
Writes results.json, results.md and PNG figures (outputs side by side per method; coherence vs compute).

A window is out of distribution when its NLL exceeds the 99.99% quantile of exact samples' NLL by more than
``--margin`` (default 0.5 nats per value): 50-step DDIM on one window already lands ~0.1-0.15 above exact samples,
while windows that mix or average styles land 20-70 above. SyncDiffusion runs on a random-backbone LPIPS-VGG (no
VGG weights offline), which makes it a cost reference more than a quality one; its rows say so.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, save_figure
from cdgs_gen.synthetic import (
    PanoramaWorld,
    VideoWorld,
    check_coherence,
    load_demo_panorama,
    load_demo_video,
    nll_threshold,
)

WORLDS = {
    "panorama": {
        "prompts": {"multimodal": "a wide landscape panorama", "styled": "a panorama at sunset"},
        "steps": 50,
        "window": 16,
        "stride": 8,
    },
    "video": {
        "prompts": {"multimodal": "a subject moving", "styled": "a red subject moving"},
        "steps": 30,
        "window": 4,
        "stride": 2,
    },
}
METHODS = ("multidiffusion", "resample", "cdgs", "syncdiffusion", "best-of-n")


def _generate(
    pipe,
    world_name: str,
    prompt: str,
    method: str,
    seeds: int,
    steps: int,
    candidates: int,
    max_resample: int,
    lpips_net=None,
):
    """One batched call for all seeds; returns the samples (latents), NFE per sample and seconds per sample."""
    core = "multidiffusion" if method == "best-of-n" else method
    b = candidates if method in ("cdgs", "best-of-n") else 1
    common = dict(
        num_inference_steps=steps,
        guidance_scale=1.0,
        method=core,
        num_candidates=b,
        max_resample=max_resample,
        eta=1.0,
        output_type="latent",
        generator=[torch.Generator().manual_seed(1000 * s + k) for s in range(seeds) for k in range(b)],
    )
    if method == "syncdiffusion":
        common.update(sync_lpips=lpips_net, eta=0.0)
    if method == "cdgs":  # this benchmark measures the paper's settings; eval.length_bench measures the default
        paper = CDGSConfig.paper_panorama if world_name == "panorama" else CDGSConfig.paper_video
        common["search"] = paper(num_candidates=b, max_resample=max_resample)
    elif method == "best-of-n":
        common["search"] = CDGSConfig.paper_panorama(method="multidiffusion", num_candidates=b)
    start = time.perf_counter()
    if world_name == "panorama":
        out = pipe([prompt] * seeds, height=64, width=512, **common)
        samples = out.images
    else:
        out = pipe([prompt] * seeds, num_frames=49, max_sequence_length=32, **common)
        samples = out.frames
    seconds = time.perf_counter() - start
    nfe = sum(out.window_evaluations.values()) / seeds
    return samples.double().cpu(), nfe, seconds / seeds


def _judge(world, samples, world_name: str, spec: dict, threshold: float) -> dict:
    axis = 2 if world_name == "panorama" else 0
    reports = [check_coherence(world, s, axis, spec["window"], spec["stride"], threshold) for s in samples]
    return {
        "coherence_rate": float(np.mean([r.coherent for r in reports])),
        "mean_nll": float(np.mean([r.mean_nll for r in reports])),
        "worst_nll": float(np.mean([r.worst_nll for r in reports])),
        "switches": float(np.mean([r.switches for r in reports])),
        "styles": [r.styles for r in reports],
    }


def run(args) -> dict:
    import lpips

    lpips_net = lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False).eval()
    results: dict = {"settings": vars(args) | {"out": str(args.out)}, "worlds": {}, "sweep": []}
    samples_for_figure: dict = {}
    for world_name, spec in WORLDS.items():
        pipe = load_demo_panorama() if world_name == "panorama" else load_demo_video()
        pipe.set_progress_bar_config(disable=True)
        world = PanoramaWorld() if world_name == "panorama" else VideoWorld()
        threshold = nll_threshold(world, spec["window"]) + args.margin
        steps = args.steps or spec["steps"]
        per_world = {"threshold": threshold, "steps": steps, "prompts": {}}
        methods = [m for m in METHODS if world_name == "panorama" or m != "syncdiffusion"]
        for prompt_kind, prompt in spec["prompts"].items():
            rows = {}
            for method in tqdm(methods, desc=f"{world_name} / {prompt_kind}", leave=False):
                candidates = args.candidates
                if method == "best-of-n":
                    # as many evaluations as cdgs spent: one ranked candidate costs multidiffusion's measured NFE
                    # (T steps x the plan's windows) plus its final P-step inversion of every window
                    p = CDGSConfig.paper_panorama().num_inversion_steps(steps)
                    one = rows["multidiffusion"]["nfe"] * (1 + p / steps)
                    candidates = max(2, round(rows["cdgs"]["nfe"] / one))
                seeds = min(args.seeds, args.sync_seeds) if method == "syncdiffusion" else args.seeds
                samples, nfe, seconds = _generate(
                    pipe, world_name, prompt, method, seeds, steps, candidates, args.max_resample, lpips_net
                )
                rows[method] = {
                    "nfe": nfe,
                    "seconds": seconds,
                    "candidates": candidates,
                    "seeds": seeds,
                    **_judge(world, samples, world_name, spec, threshold),
                }
                _checkpoint(
                    args.out, {**results, "partial": {"world": world_name, "prompt": prompt_kind, "rows": rows}}
                )
                samples_for_figure[(world_name, prompt_kind, method)] = samples[:3]
            base = rows["multidiffusion"]
            for r in rows.values():
                r["nfe_ratio"] = r["nfe"] / base["nfe"]
                r["seconds_ratio"] = r["seconds"] / base["seconds"]
            per_world["prompts"][prompt_kind] = {"prompt": prompt, "methods": rows}
        results["worlds"][world_name] = per_world
        if world_name == "panorama" and not args.no_sweep:
            prompt = spec["prompts"]["multimodal"]
            grid = [(b, u) for b in args.sweep_candidates for u in args.sweep_resample]
            for b, u in tqdm(grid, desc="sweep", leave=False):
                samples, nfe, seconds = _generate(pipe, world_name, prompt, "cdgs", args.sweep_seeds, steps, b, u)
                judged = _judge(world, samples, world_name, spec, threshold)
                results["sweep"].append(
                    {
                        "num_candidates": b,
                        "max_resample": u,
                        "nfe": nfe,
                        "seconds": seconds,
                        "coherence_rate": judged["coherence_rate"],
                        "switches": judged["switches"],
                    }
                )
    results["figures"] = _figures(args.out, results, samples_for_figure, load_demo_panorama().vae)
    return results


def _checkpoint(out: Path, results: dict) -> None:
    """Writes what is done so far, so an interrupted run loses nothing."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.partial.json").write_text(json.dumps(results, indent=2, default=str))


def _table(results: dict) -> str:
    lines = []
    for world_name, per_world in results["worlds"].items():
        for prompt_kind, block in per_world["prompts"].items():
            lines += [
                f'### {world_name}, {prompt_kind} prompt: "{block["prompt"]}" '
                f"({results['settings']['seeds']} seeds, T={per_world['steps']})",
                "",
                "| method | coherent | mean NLL | worst NLL | switches | NFE / sample | x MD | s / sample | x MD |",
                "|---|---|---|---|---|---|---|---|---|",
            ]
            for method, r in block["methods"].items():
                name = method + (f" (N={r['candidates']})" if method == "best-of-n" else "")
                name += f" (random LPIPS, {r['seeds']} seeds)" if method == "syncdiffusion" else ""
                lines.append(
                    f"| {name} | {r['coherence_rate']:.2f} | {r['mean_nll']:.2f} | {r['worst_nll']:.2f} | "
                    f"{r['switches']:.2f} | {r['nfe']:.0f} | {r['nfe_ratio']:.1f} | {r['seconds']:.3f} | "
                    f"{r['seconds_ratio']:.1f} |"
                )
            lines.append("")
    if results["sweep"]:
        lines += [
            "### cdgs sweep (panorama, multimodal prompt)",
            "",
            "| B | U_T | coherent | switches | NFE / sample | s / sample |",
            "|---|---|---|---|---|---|",
        ]
        for r in results["sweep"]:
            lines.append(
                f"| {r['num_candidates']} | {r['max_resample']} | {r['coherence_rate']:.2f} | "
                f"{r['switches']:.2f} | {r['nfe']:.0f} | {r['seconds']:.3f} |"
            )
    return "\n".join(lines) + "\n"


def _figures(out: Path, results: dict, samples: dict, vae) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    written = []
    for world_name in results["worlds"]:
        keys = [k for k in samples if k[0] == world_name]
        fig, axes = plt.subplots(len(keys), 1, figsize=(10, 1.5 * len(keys) + 0.5), squeeze=False)
        for ax, key in zip(axes[:, 0], keys):
            z = samples[key]
            if world_name == "panorama":
                img = torch.cat(list(vae.decode(z.float()).sample), dim=1)  # stack 3 panoramas vertically
            else:  # every latent frame of the first clip side by side
                frames = z[0].float()  # (F, C, H, W)
                img = torch.nn.functional.interpolate(torch.cat(list(frames), dim=-1)[None], scale_factor=4)[0]
            ax.imshow(((img.permute(1, 2, 0).clamp(-1, 1) + 1) / 2).numpy())
            ax.set_title(f"{key[1]} prompt, {key[2]}", fontsize=8, loc="left")
            ax.axis("off")
        path = out / f"outputs_{world_name}.png"
        written.append(save_figure(fig, path, dpi=100))
    fig, ax = plt.subplots(figsize=(6, 4))
    for world_name, per_world in results["worlds"].items():
        rows = per_world["prompts"]["multimodal"]["methods"]
        for method, r in rows.items():
            ax.scatter(r["nfe"], r["coherence_rate"], marker="o" if world_name == "panorama" else "s")
            ax.annotate(f"{world_name[:4]} {method}", (r["nfe"], r["coherence_rate"]), fontsize=7)
    if results["sweep"]:
        pts = sorted((r["nfe"], r["coherence_rate"]) for r in results["sweep"])
        ax.plot(*zip(*pts), "k--", lw=0.8, label="cdgs sweep (B, U_T), panorama")
        ax.legend(fontsize=7)
    ax.set_xscale("log")
    ax.set(
        xlabel="window evaluations per sample",
        ylabel="coherence rate",
        ylim=(-0.05, 1.05),
        title="coherence vs compute (multimodal prompt)",
    )
    path = out / "coherence_vs_compute.png"
    written.append(save_figure(fig, path, dpi=110))
    return written


def main(argv=None) -> dict:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--steps", type=int, default=None, help="override T (default 50 panorama, 30 video)")
    parser.add_argument("--candidates", type=int, default=10)
    parser.add_argument("--max-resample", type=int, default=10)
    parser.add_argument("--margin", type=float, default=0.5, help="nats per value above exact samples' quantile")
    parser.add_argument("--sweep-candidates", type=int, nargs="+", default=[2, 5, 10])
    parser.add_argument("--sweep-resample", type=int, nargs="+", default=[1, 5, 10])
    parser.add_argument("--sweep-seeds", type=int, default=10)
    parser.add_argument(
        "--sync-seeds",
        type=int,
        default=20,
        help="seeds for syncdiffusion, whose LPIPS backward is slow on CPU (default 20)",
    )
    parser.add_argument("--no-sweep", action="store_true")
    parser.add_argument("--quick", action="store_true", help="2 seeds, 8 steps, B=3, U_T=2, no sweep (a smoke run)")
    parser.add_argument("--out", type=Path, default=Path("runs/synthetic"))
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.steps, args.candidates, args.max_resample, args.no_sweep = 2, 8, 3, 2, True
        args.sync_seeds = 2
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    results = run(args)
    table = _table(results)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.md").write_text(table)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    print(table)
    print("wrote:", ", ".join([str(args.out / "results.json"), str(args.out / "results.md"), *results["figures"]]))
    return results


if __name__ == "__main__":
    main()
