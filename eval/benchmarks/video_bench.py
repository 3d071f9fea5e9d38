"""Long-video cost per method, and the effect of the first-latent weight, side by side in one run.

    python -m cdgs_gen.eval.benchmarks.video_bench                         # tiny random-weight CogVideoX on CPU
    python -m cdgs_gen.eval.benchmarks.video_bench --architecture cogvideox-2b --device cuda --dtype float16 \\
        --height 480 --width 720 --frames 49 349 --steps 30 --candidates 10     # the 2B transformer, random weights
    python -m cdgs_gen.eval.benchmarks.video_bench --count-only    # Wan 2.1 / 2.2 and LTX-Video plans and counts

Table 1: seconds, transformer window-evaluations and peak memory per video for multidiffusion / resample / cdgs
(each CPU method in a fresh process for its own peak RSS; CUDA: max_memory_allocated). Random weights measure the
cost structure, not video quality; the text encoder is bypassed with random prompt embeddings in 2B mode.

Table 2 (tiny model): the causal VAE's first-latent problem. A window that starts mid-video sees a four-frame latent
at its first position. We measure, on the final latents, the jump |z_{f} - z_{f-1}| at frames where a window starts
relative to the jump elsewhere, with first_latent_weight 1.0 (no special treatment) and 0.1 (the default).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import resource
import time

import torch

from cdgs_gen.eval.benchmarks.common import benchmark_parser


def build_pipeline(args):
    from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
    from cdgs_gen.testing.tiny_components import tiny_cogvideox_components

    if args.architecture == "tiny":
        comps = tiny_cogvideox_components()
    else:  # CogVideoX-2B transformer and VAE configs, random weights; a stand-in text encoder (embeds are given)
        from diffusers import AutoencoderKLCogVideoX, CogVideoXTransformer3DModel

        comps = tiny_cogvideox_components()
        comps["transformer"] = CogVideoXTransformer3DModel(
            num_attention_heads=30,
            attention_head_dim=64,
            in_channels=16,
            out_channels=16,
            num_layers=30,
            sample_frames=49,
            sample_height=60,
            sample_width=90,
            patch_size=2,
            text_embed_dim=4096,
            time_embed_dim=512,
            max_text_seq_length=226,
        ).eval()
        comps["vae"] = AutoencoderKLCogVideoX().eval()
    pipe = CDGSLongVideoPipeline(**comps)
    pipe.to(device=args.device, dtype=getattr(torch, args.dtype))
    pipe.set_progress_bar_config(disable=True)
    return pipe


def measure(method: str, frames: int, args, first_latent_weight: float = 0.1, seed: int = 0) -> dict:
    pipe = build_pipeline(args)
    cuda = args.device.startswith("cuda")
    kwargs = {}
    if args.architecture != "tiny":
        g = torch.Generator().manual_seed(0)
        dim = pipe.transformer.config.text_embed_dim
        embeds = torch.randn(1, 226, dim, generator=g).to(args.device, getattr(torch, args.dtype))
        kwargs = {"prompt_embeds": embeds, "negative_prompt_embeds": torch.zeros_like(embeds)}
    else:
        kwargs = {"prompt": "a red ball", "max_sequence_length": 16}
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    out = pipe(
        num_frames=frames,
        height=args.height,
        width=args.width,
        num_inference_steps=args.steps,
        method=method,
        num_candidates=1 if method == "multidiffusion" else args.candidates,
        max_resample=args.max_resample,
        output_type=args.output_type,
        max_batch_windows=args.max_batch_windows,
        first_latent_weight=first_latent_weight,
        generator=torch.Generator(args.device).manual_seed(seed),
        vae_tiling_decode=cuda,
        **kwargs,
    )
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated() if cuda else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    result = {"seconds": seconds, "evals": out.window_evaluations, "peak_bytes": peak}
    if args.output_type == "latent":
        result["latents"] = out.frames.float().cpu()
    return result


def _isolated(fn, *a, **k):
    ctx = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
        return pool.submit(fn, *a, **k).result()


def boundary_jump_ratio(latents: torch.Tensor, window: int, stride: int) -> float:
    """Mean frame-to-frame jump at window starts (f = start > 0) over the mean jump at the other frames."""
    jumps = (latents[:, 1:] - latents[:, :-1]).abs().flatten(2).mean(-1).mean(0)  # jump into frame f = index + 1
    length = latents.shape[1]
    starts = set(range(stride, length - window + 1, stride)) | {length - window}
    at = [f - 1 for f in sorted(starts) if f > 0]
    other = [i for i in range(len(jumps)) if i not in at]
    return (jumps[at].mean() / jumps[other].mean()).item()


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--architecture", choices=["tiny", "cogvideox-2b"], default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=64)
    parser.add_argument("--frames", type=int, nargs="+", default=[9, 49])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--candidates", type=int, default=4)
    parser.add_argument("--max-resample", type=int, default=4)
    parser.add_argument("--max-batch-windows", type=int, default=None)
    parser.add_argument("--output-type", default="latent", choices=["latent", "np"])
    parser.add_argument("--seeds", type=int, default=8, help="seeds for the first-latent table (tiny only)")
    parser.add_argument(
        "--count-only", action="store_true", help="only the Wan window plans and evaluation counts at 480p"
    )
    args = parser.parse_args(argv)
    if args.count_only:
        from cdgs_gen.eval.benchmarks.family_plans import print_plans, video_plans

        rows = video_plans()
        print_plans(rows, "Wan and LTX-Video long videos (window evaluations)")
        return rows
    run = (lambda *a, **k: _isolated(measure, *a, **k)) if args.device == "cpu" else measure

    print(
        f"\n{args.architecture} CogVideoX ({args.dtype}, {args.device}), {args.height}x{args.width}, "
        f"T={args.steps}, B={args.candidates}, U_T={args.max_resample}"
    )
    mem = "peak GiB" if args.device != "cpu" else "peak RSS GiB"
    print(f"{'frames':>7} {'method':<16}{'window evals':>14}{'x':>7}{'seconds':>10}{'x':>7}{mem:>14}  by phase")
    table = {}
    for frames in args.frames:
        for method in ("multidiffusion", "resample", "cdgs"):
            table[(frames, method)] = r = run(method, frames, args)
            base = table[(frames, "multidiffusion")]
            evals, base_evals = sum(r["evals"].values()), sum(base["evals"].values())
            print(
                f"{frames:>7} {method:<16}{evals:>14}{evals / base_evals:>7.1f}{r['seconds']:>10.2f}"
                f"{r['seconds'] / base['seconds']:>7.1f}{r['peak_bytes'] / 2**30:>14.2f}  {r['evals']}"
            )

    if args.architecture == "tiny" and args.output_type == "latent":
        frames = max(args.frames)
        print(
            f"\nfirst-latent weight at window starts ({frames} frames, multidiffusion, {args.seeds} seeds): "
            "jump at window starts / jump elsewhere (1.0 = no seam)"
        )
        window, stride = 3, 2
        for weight in (1.0, 0.1):
            ratios = [
                boundary_jump_ratio(
                    run("multidiffusion", frames, args, first_latent_weight=weight, seed=s)["latents"], window, stride
                )
                for s in range(args.seeds)
            ]
            t = torch.tensor(ratios)
            print(f"  first_latent_weight={weight:<4} ratio {t.mean():.3f} +- {t.std():.3f}")
    return table


if __name__ == "__main__":
    main()
