"""Window plans and window-evaluation counts of every family at its real default size.

    python -m cdgs_gen.eval.benchmarks.family_plans [--kind panorama video] [--preset NAME] [--set field=value ...]
    python -m cdgs_gen.eval.benchmarks.family_plans --anchors      # also the default with a user's anchor

Each checkpoint's CDGS pipeline is built from its shipped config on the meta device
(:func:`cdgs_gen.testing.meta_pipeline`: the real UNet / transformer and VAE, no weights) and the call is resolved by
the pipeline's own checks (``resolve_call``): SD 2 base at 512x4608 px, SDXL, FLUX.1-dev / schnell, SD3.5 large /
medium, Z-Image-Turbo, Qwen-Image and FLUX.2 at 1024x4096 px, CogVideoX-5B at 49 (one native clip) and 349
frames, Wan 2.1 / 2.2 at 480p from 81 to 321 frames, LTX-Video at 704x480 from 161 to 641 frames. The ``cdgs`` row is
the pipeline's default, or ``--preset``'s config with ``--set``'s fields on top. The counts come from the real search
loop on the real plan and the checkpoint's own scheduler (its shift set as the pipeline sets it), with a free stand-in
model: they depend on the plan, the schedule and the search settings, not on the weights. A window evaluation is one
window through the transformer (a CFG pair counts once; true CFG doubles the model calls, not this count).
``panorama_bench --count-only`` and ``video_bench --count-only`` print the same tables.
"""

from __future__ import annotations

import torch

from cdgs_gen import Anchors, CDGSConfig, WindowCompositor, plan_windows
from cdgs_gen.config import PRESETS
from cdgs_gen.cost import planned_cost
from cdgs_gen.eval.benchmarks.common import benchmark_parser, field_changes

# (fixture, call at the real default size, the family's default steps)
PANORAMA_FAMILIES = [
    ("sd2_base", dict(height=512, width=4608, num_inference_steps=50)),
    ("sdxl_base", dict(height=1024, width=4096, num_inference_steps=50)),
    ("flux1_dev", dict(height=1024, width=4096, num_inference_steps=28)),
    ("flux1_schnell", dict(height=1024, width=4096, num_inference_steps=4)),
    ("sd35_large", dict(height=1024, width=4096, num_inference_steps=28)),
    ("sd35_medium", dict(height=1024, width=4096, num_inference_steps=40)),
    ("z_image_turbo", dict(height=1024, width=4096, num_inference_steps=9, guidance_scale=0.0)),  # the card's call
    ("qwen_image", dict(height=1024, width=4096, num_inference_steps=50, negative_prompt=" ")),  # true CFG at 4
    ("flux2_dev", dict(height=1024, width=4096, num_inference_steps=50, guidance_scale=4.0)),  # guidance embedding
    ("flux2_klein_4b", dict(height=1024, width=4096, num_inference_steps=4, guidance_scale=1.0)),  # step-distilled
    ("flux2_klein_base_4b", dict(height=1024, width=4096, num_inference_steps=50, guidance_scale=4.0)),
]
VIDEO_FAMILIES = (
    [("cogvideox_5b", dict(num_frames=frames, num_inference_steps=50)) for frames in (49, 349)]
    + [
        (name, dict(num_frames=frames, num_inference_steps=50))
        for name in ("wan21_t2v_1_3b", "wan21_t2v_14b", "wan22_ti2v_5b", "wan22_t2v_a14b")
        for frames in (81, 321)
    ]
    + [
        ("ltx_video_0_9", dict(num_frames=frames, height=480, width=704, num_inference_steps=50))
        for frames in (161, 641)
    ]
    + [("hunyuan_video15_480p_t2v", dict(num_frames=frames, num_inference_steps=50)) for frames in (121, 481)]
)


# ``--anchors``: the default's rows with a user's anchor (its windows are guided; a window inside it is skipped), as
# the pipelines pass them to ``planned_cost``: a one-window photo (panoramas) along the latent width, latent frames
# (videos; a clip is one window, keyframes the last four latents)
PANORAMA_ANCHORS = {
    "photo left": lambda w, win: [(0, win)],
    "photo centred": lambda w, win: [((w - win) // 2, (w + win) // 2)],
    "photos at both ends": lambda w, win: [(0, win), (w - win, w)],
}
VIDEO_ANCHORS = {
    "image": lambda f, win: [(0, 1)],
    "clip": lambda f, win: [(0, win)],
    "clip + keyframes": lambda f, win: [(0, win), (f - 4, f)],
}


def _anchors(latent_shape, axis: int, spans) -> Anchors:
    """Anchors holding ``spans`` (start, end) of latent axis ``axis`` (of ``latent_shape``) whole."""
    mask = torch.zeros(1, *latent_shape, dtype=torch.bool)
    for a, b in spans:
        mask.narrow(axis + 1, a, b - a).fill_(True)
    return Anchors(mask, torch.zeros(()))


def _count(pipe, args, config: CDGSConfig, compositor: WindowCompositor, latent_shape, anchors=None) -> dict:
    """Window evaluations of one call, by the real search on a stand-in (:func:`cdgs_gen.cost.planned_cost`: the
    count depends on the windowed axes only): ``{"evaluations": by phase, "at most": the count when the pass must
    render every candidate it may (best first), else the same total}``."""
    scheduler = type(pipe.scheduler).from_config(pipe.scheduler.config)
    pipe._set_schedule(scheduler, args.num_inference_steps, args)
    cost = planned_cost(scheduler, compositor, config, latent_shape, anchors)
    return {"evaluations": cost.by_phase, "at most": cost.at_most or cost.total}


def _panorama_tokens(pipe, args) -> int:
    """Tokens (latent px for a UNet) per window."""
    if hasattr(pipe, "_window_tokens"):
        return pipe._window_tokens(args)
    return args.window_size**2


def _resolve(pipe, method: str, search: CDGSConfig | None, call: dict):
    if method == "cdgs" and search is not None:
        return pipe.resolve_call(search=search, **call)
    return pipe.resolve_call(method=method, **call)


def panorama_plans(
    methods=("multidiffusion", "cdgs"), search: CDGSConfig | None = None, with_anchors: bool = False
) -> list[dict]:
    from cdgs_gen.pipelines.panorama_body import panorama_compositor
    from cdgs_gen.testing import meta_pipeline

    rows = []
    for name, call in PANORAMA_FAMILIES:
        pipe = meta_pipeline(name)
        for method in methods:
            args, config = _resolve(pipe, method, search, dict(prompt="a mountain range", **call))
            f = pipe.vae_scale_factor
            h, w = args.height // f, args.width // f
            compositor = panorama_compositor(h, w, args.window_size, args.stride, False, None)
            rows_in = h if h > args.window_size else 1
            rows.append(
                {
                    "checkpoint": name,
                    "method": method,
                    "size": f"{args.height}x{args.width}",
                    "latent": f"{h}x{w}",
                    "window": args.window_size,
                    "stride": args.stride,
                    "windows": compositor.num_windows,
                    "tokens per window": _panorama_tokens(pipe, args),
                    "steps": args.num_inference_steps,
                    # an axis no window cuts does not change the count: one row stands in for it
                    **_count(pipe, args, config, compositor, (1, rows_in, w)),
                }
            )
            if with_anchors and method == "cdgs":
                rows += _anchored_rows(rows[-1], pipe, args, config, compositor, (1, rows_in, w), 2,
                                       PANORAMA_ANCHORS, w, args.window_size)  # fmt: skip
    return rows


def _anchored_rows(row, pipe, args, config, compositor, shape, axis, kinds, length, window) -> list[dict]:
    """``row`` (the default's) again with each of ``kinds``' anchors along latent axis ``axis`` of ``length``."""
    out = []
    for label, spans in kinds.items():
        anchors = _anchors(shape, axis, spans(length, window))
        out.append({**row, "method": f"cdgs, {label}", **_count(pipe, args, config, compositor, shape, anchors)})
    return out


def video_plans(
    methods=("multidiffusion", "cdgs"), search: CDGSConfig | None = None, with_anchors: bool = False
) -> list[dict]:
    from cdgs_gen.testing import meta_pipeline

    rows = []
    for name, call in VIDEO_FAMILIES:
        pipe = meta_pipeline(name)
        for method in methods:
            args, config = _resolve(pipe, method, search, dict(prompt="a fox", **call))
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
                    **_count(pipe, args, config, compositor, (frames, 1, 1, 1)),  # windows cut time only
                }
            )
            if with_anchors and method == "cdgs" and compositor.num_windows > 1:
                rows += _anchored_rows(rows[-1], pipe, args, config, compositor, (frames, 1, 1, 1), 0,
                                       VIDEO_ANCHORS, frames, window)  # fmt: skip
    return rows


def print_plans(rows: list[dict], title: str) -> None:
    print(f"\n{title}")
    head = ("checkpoint", "method", "size", "latent", "window", "stride", "windows", "tokens/window", "steps")
    print("| " + " | ".join(head) + " | evaluations | x MD | by phase | at most (every candidate rendered) |")
    print("|" + "---|" * (len(head) + 4))
    base = {}
    for r in rows:
        total = sum(r["evaluations"].values())
        key = (r["checkpoint"], r["size"])
        base.setdefault(key, total)  # multidiffusion comes first for each size
        cells = [r["checkpoint"], r["method"], r["size"], r["latent"], r["window"], r["stride"], r["windows"]]
        cells += [r["tokens per window"], r["steps"], total, f"{total / base[key]:.2f}", r["evaluations"]]
        cells += [f"{r['at most']} ({r['at most'] / base[key]:.2f}x)"]
        print("| " + " | ".join(str(c) for c in cells) + " |")


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--kind", nargs="+", default=["panorama", "video"], choices=["panorama", "video"])
    parser.add_argument(
        "--preset", default=None, choices=PRESETS, help="the cdgs row's config (default: the pipeline's)"
    )
    parser.add_argument("--set", dest="sets", nargs="*", default=[], metavar="FIELD=VALUE")
    parser.add_argument("--anchors", action="store_true", help="also the cdgs row with a photo / image / clip")
    args = parser.parse_args(argv)
    search = None
    if args.preset or args.sets:
        try:
            changes = field_changes(args.sets)
            search = CDGSConfig.preset(args.preset or "panorama", **changes)
        except (TypeError, ValueError) as error:
            parser.error(str(error))
    out = {}
    if "panorama" in args.kind:
        out["panorama"] = panorama_plans(search=search, with_anchors=args.anchors)
        print_plans(out["panorama"], "Flow-matching panoramas at their real default sizes (window evaluations)")
    if "video" in args.kind:
        out["video"] = video_plans(search=search, with_anchors=args.anchors)
        print_plans(out["video"], "Wan and LTX-Video long videos (window evaluations)")
    return out


if __name__ == "__main__":
    main()
