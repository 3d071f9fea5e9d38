"""Window plans and window-evaluation counts of the flow-matching families at their real default sizes.

    python -m cdgs_gen.eval.benchmarks.family_plans [--kind panorama video]

Each checkpoint's CDGS pipeline is built from its shipped config on the meta device
(:func:`cdgs_gen.testing.meta_pipeline`: the real transformer and VAE, no weights) and the call is resolved by the
pipeline's own checks (``resolve_call``): FLUX.1-dev / schnell and SD3.5 large / medium at 1024x4096 px, Wan 2.1 /
2.2 at 480p from 81 (one native clip) to 321 frames, LTX-Video at 704x480 from 161 to 641 frames. The counts come
from the real search loop on the real plan and the checkpoint's own scheduler (its shift set as the pipeline sets
it), with a free stand-in model: they depend on the plan, the schedule and the search settings, not on the weights.
A window evaluation is one window through the transformer (a CFG pair counts once; true CFG doubles the model
calls, not this count). ``panorama_bench --count-only`` and ``video_bench --count-only`` print the same tables.
"""

from __future__ import annotations

import torch
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.eval.benchmarks.common import benchmark_parser

# (fixture, call at the real default size, the family's default steps)
PANORAMA_FAMILIES = [
    ("flux1_dev", dict(height=1024, width=4096, num_inference_steps=28)),
    ("flux1_schnell", dict(height=1024, width=4096, num_inference_steps=4)),
    ("sd35_large", dict(height=1024, width=4096, num_inference_steps=28)),
    ("sd35_medium", dict(height=1024, width=4096, num_inference_steps=40)),
]
VIDEO_FAMILIES = [
    (name, dict(num_frames=frames, num_inference_steps=50))
    for name in ("wan21_t2v_1_3b", "wan21_t2v_14b", "wan22_ti2v_5b", "wan22_t2v_a14b")
    for frames in (81, 321)
] + [
    ("ltx_video_0_9", dict(num_frames=frames, height=480, width=704, num_inference_steps=50)) for frames in (161, 641)
]


def _count(pipe, args, config: CDGSConfig, compositor: WindowCompositor, latent_shape) -> dict:
    """Window evaluations per phase of one call, by the real search on a one-channel stand-in latent (the count
    depends on the windowed axes only)."""
    scheduler = type(pipe.scheduler).from_config(pipe.scheduler.config)
    pipe._set_schedule(scheduler, args.num_inference_steps, args)
    latents = torch.randn(config.population, *latent_shape, generator=torch.Generator().manual_seed(0))
    result = guided_search(
        lambda windows, t, rows: 0.1 * windows,
        latents,
        ResamplingScheduler(scheduler),
        compositor,
        config,
        generator=torch.Generator().manual_seed(1),
        hooks=SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True)),
    )
    return dict(result.stats.by_phase)


def panorama_plans(methods=("multidiffusion", "cdgs")) -> list[dict]:
    from cdgs_gen.pipelines.panorama_body import panorama_compositor
    from cdgs_gen.testing import meta_pipeline

    rows = []
    for name, call in PANORAMA_FAMILIES:
        pipe = meta_pipeline(name)
        for method in methods:
            args, config = pipe.resolve_call(prompt="a mountain range", method=method, **call)
            f = pipe.vae_scale_factor
            h, w = args.height // f, args.width // f
            compositor = panorama_compositor(h, w, args.window_size, args.stride, False, None)
            rows.append(
                {
                    "checkpoint": name,
                    "method": method,
                    "size": f"{args.height}x{args.width}",
                    "latent": f"{h}x{w}",
                    "window": args.window_size,
                    "stride": args.stride,
                    "windows": compositor.num_windows,
                    "tokens per window": pipe._window_tokens(args),
                    "steps": args.num_inference_steps,
                    # an axis no window cuts does not change the count: one row stands in for it
                    "evaluations": _count(pipe, args, config, compositor, (1, h if h > args.window_size else 1, w)),
                }
            )
    return rows


def video_plans(methods=("multidiffusion", "cdgs")) -> list[dict]:
    from cdgs_gen.testing import meta_pipeline

    rows = []
    for name, call in VIDEO_FAMILIES:
        pipe = meta_pipeline(name)
        for method in methods:
            args, config = pipe.resolve_call(prompt="a fox", method=method, **call)
            frames = (args.num_frames - 1) // pipe.vae_scale_factor_temporal + 1
            s = pipe.vae_scale_factor_spatial
            h, w = args.height // s, args.width // s
            window = min(args.window_frames, frames)
            compositor = WindowCompositor({1: plan_windows(frames, window, args.stride)})
            rows.append(
                {
                    "checkpoint": name,
                    "method": method,
                    "size": f"{args.num_frames} frames {args.height}x{args.width}",
                    "latent": f"{frames}x{h}x{w}",
                    "window": window,
                    "stride": args.stride,
                    "windows": compositor.num_windows,
                    "tokens per window": window * (h // pipe._spatial_patch()) * (w // pipe._spatial_patch()),
                    "steps": args.num_inference_steps,
                    "evaluations": _count(pipe, args, config, compositor, (frames, 1, 1, 1)),  # windows cut time only
                }
            )
    return rows


def print_plans(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    head = ("checkpoint", "method", "size", "latent", "window", "stride", "windows", "tokens/window", "steps")
    print("| " + " | ".join(head) + " | evaluations | x MD | by phase |")
    print("|" + "---|" * (len(head) + 3))
    base = {}
    for r in rows:
        total = sum(r["evaluations"].values())
        key = (r["checkpoint"], r["size"])
        base.setdefault(key, total)  # multidiffusion comes first for each size
        cells = [r["checkpoint"], r["method"], r["size"], r["latent"], r["window"], r["stride"], r["windows"]]
        cells += [r["tokens per window"], r["steps"], total, f"{total / base[key]:.2f}", r["evaluations"]]
        print("| " + " | ".join(str(c) for c in cells) + " |")


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--kind", nargs="+", default=["panorama", "video"], choices=["panorama", "video"])
    args = parser.parse_args(argv)
    out = {}
    if "panorama" in args.kind:
        out["panorama"] = panorama_plans()
        print_plans(out["panorama"], "Flow-matching panoramas at their real default sizes (window evaluations)")
    if "video" in args.kind:
        out["video"] = video_plans()
        print_plans(out["video"], "Wan and LTX-Video long videos (window evaluations)")
    return out


if __name__ == "__main__":
    main()
