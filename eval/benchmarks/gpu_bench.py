"""Seconds per panorama / video on an accelerator: the real architectures with random weights, the default against
multidiffusion in the same process.

    python -m cdgs_gen.eval.benchmarks.gpu_bench                       # SD 2 base, FLUX.1-dev, Wan 2.1 1.3B on cuda
    python -m cdgs_gen.eval.benchmarks.gpu_bench --archs wan --frames 161 --steps 50
    python -m cdgs_gen.eval.benchmarks.gpu_bench --device cpu --dtype float32 --layers 1 --steps 2 --small
        # the same code path on a CPU: one transformer block, small sizes (a check that the script runs)

Each architecture is built from its checkpoint's shipped config (``testing/checkpoints``) with diffusers' random
initialisation directly on the device: the SD 2 base UNet, VAE and a 23-layer CLIP text encoder
(:func:`~cdgs_gen.eval.benchmarks.panorama_bench.sd2_base_components`); the FLUX.1-dev transformer (12B) and VAE and
the Wan 2.1 1.3B transformer and VAE (:func:`cdgs_gen.testing.checkpoint_pipeline`; no text encoders: the prompt is
a random embedding of the encoders' shape, which costs nothing the comparison depends on). Random weights measure the
cost structure (model evaluations, seconds, memory), not image quality.

Methods: multidiffusion, the CDGS default, and the default with an image (``cdgs-image``: a photo at a panorama's left
end, one window, or a video's first frame, guided by reconstruction with the forward-difference gradient;
``cdgs-image-backward``: the same by autograd, with diffusers' gradient checkpointing for the guided calls), so the
seconds and the peak memory of the two gradients stand side by side.

Per architecture and method, one warm-up call at one step, then one timed call (``torch.cuda.synchronize`` around
it); the table prints seconds, window evaluations, both as multiples of multidiffusion's, and peak memory. Default
sizes: SD 2 at 512x2048 px and T = 50, FLUX.1-dev at 1024x2048 px and T = 28, Wan at 480x832 and 161 frames (two
native clips) and T = 50: about 5-10 minutes on an H100 for all three (the CDGS default at 2x multidiffusion).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import torch

from cdgs_gen.eval.benchmarks.common import benchmark_parser

ARCHS = ("sd2", "flux", "wan")
METHODS = ("multidiffusion", "cdgs", "cdgs-image", "cdgs-image-backward")
# the anchored rows: a photo at the panorama's left end (one window, random pixels) or a video's first frame, guided
# by reconstruction with the default's forward-difference gradient, or by autograd (``reconstruction_gradient``)
ANCHORED = {"cdgs-image": "finite_difference", "cdgs-image-backward": "backward"}


def build(arch: str, device: str, dtype: torch.dtype, layers: int | None):
    """The architecture's CDGS pipeline with random weights on ``device``."""
    if arch == "sd2":
        from cdgs_gen.eval.benchmarks.panorama_bench import sd2_base_components
        from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline

        with tempfile.TemporaryDirectory() as tmp, torch.device(device):
            pipe = CDGSPanoramaPipeline(**sd2_base_components(Path(tmp)))
    else:
        from cdgs_gen.testing import checkpoint_pipeline

        overrides = None
        if layers is not None:
            overrides = {"num_layers": layers, **({"num_single_layers": layers} if arch == "flux" else {})}
        name = {"flux": "flux1_dev", "wan": "wan21_t2v_1_3b"}[arch]
        pipe = checkpoint_pipeline(name, device=device, transformer_overrides=overrides)
    pipe.to(device=device, dtype=dtype)
    pipe.set_progress_bar_config(disable=True)
    return pipe


def call_arguments(arch: str, args, device: str, dtype: torch.dtype) -> dict:
    """The call's size and conditioning; the flow families get random prompt embeddings of their encoders' shape."""
    g = torch.Generator(device).manual_seed(0)

    def embedding(*shape):
        return torch.randn(*shape, generator=g, device=device, dtype=dtype)

    text = 32 if args.small else 512  # T5 tokens
    if arch == "sd2":
        height, width = (256, 1024) if args.small else (512, 2048)
        return dict(prompt="a panorama", height=height, width=width, num_inference_steps=args.steps or 50)
    if arch == "flux":
        height, width = (256, 512) if args.small else (1024, 2048)
        window = {"window_size": 32} if args.small else {}
        return dict(
            prompt_embeds=embedding(1, text, 4096),
            pooled_prompt_embeds=embedding(1, 768),
            height=height,
            width=width,
            num_inference_steps=args.steps or 28,
            **window,
        )
    height, width = (240, 416) if args.small else (480, 832)
    frames = 41 if args.small else args.frames
    window = {"window_frames": 6} if args.small else {}  # latent frames
    return dict(
        prompt_embeds=embedding(1, text, 4096),
        negative_prompt_embeds=embedding(1, text, 4096),
        height=height,
        width=width,
        num_frames=frames,
        num_inference_steps=args.steps or 50,
        **window,
    )


def method_arguments(arch: str, call: dict, method: str, device: str) -> dict:
    """``method=`` and what it needs: a population of one for multidiffusion, an image and the gradient's search
    config for the anchored rows."""
    if method not in ANCHORED:
        return {"method": method, **({"num_candidates": 1} if method == "multidiffusion" else {})}
    from cdgs_gen import CDGSConfig

    side = call["height"]  # a square photo: one window of the panoramas' plans at the default sizes
    image = torch.rand(3, side, call["width"] if arch == "wan" else side, generator=torch.Generator().manual_seed(1))
    where = {} if arch == "wan" else {"image_position": "left"}
    return {"image": image.to(device), "search": CDGSConfig(reconstruction_gradient=ANCHORED[method]), **where}


def timed_call(pipe, call: dict, method: str, device: str, arch: str = "sd2") -> dict:
    cuda = device.startswith("cuda")
    kwargs = method_arguments(arch, call, method, device)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    out = pipe(**call, output_type="latent", generator=torch.Generator(device).manual_seed(0), **kwargs)
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    return {
        "seconds": seconds,
        "evaluations": sum(out.window_evaluations.values()),
        "by_phase": dict(out.window_evaluations),
        "peak_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
    }


def main(argv=None) -> dict:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--archs", nargs="+", choices=ARCHS, default=list(ARCHS))
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))  # the anchored ones too
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float16", "float32"))
    parser.add_argument("--steps", type=int, default=None, help="sampling steps (default: the family's)")
    parser.add_argument("--frames", type=int, default=161, help="Wan frames (4k + 1)")
    parser.add_argument("--layers", type=int, default=None, help="transformer blocks (default: the checkpoint's)")
    parser.add_argument("--small", action="store_true", help="small sizes, for a run on a CPU")
    parser.add_argument("--out", default=None, help="write the rows as JSON here")
    args = parser.parse_args(argv)
    dtype = getattr(torch, args.dtype)
    card = torch.cuda.get_device_name() if args.device.startswith("cuda") else args.device
    rows = {}
    for arch in args.archs:
        pipe = build(arch, args.device, dtype, args.layers)
        call = call_arguments(arch, args, args.device, dtype)
        timed_call(pipe, {**call, "num_inference_steps": 1}, "multidiffusion", args.device)  # warm-up
        for method in args.methods:
            rows[(arch, method)] = timed_call(pipe, call, method, args.device, arch)
            print(f"{arch} {method}: {rows[(arch, method)]}", flush=True)
        del pipe
        if args.device.startswith("cuda"):
            torch.cuda.empty_cache()
    print(f"\n{card}, {args.dtype}, random weights; seconds per sample, one timed call each")
    print(f"{'architecture':<14}{'method':<16}{'seconds':>9}{'x MD':>7}{'evals':>8}{'x MD':>7}{'peak GiB':>10}")
    for (arch, method), row in rows.items():
        base = rows.get((arch, "multidiffusion"))
        ratio_s = f"{row['seconds'] / base['seconds']:.2f}" if base else "-"
        ratio_e = f"{row['evaluations'] / base['evaluations']:.2f}" if base else "-"
        peak = f"{row['peak_gib']:.1f}" if row["peak_gib"] is not None else "-"
        print(f"{arch:<14}{method:<16}{row['seconds']:>9.1f}{ratio_s:>7}{row['evaluations']:>8}{ratio_e:>7}{peak:>10}")
    if args.out:
        payload = {
            "card": card,
            "dtype": args.dtype,
            "rows": [{"arch": a, "method": m, **r} for (a, m), r in rows.items()],
        }
        Path(args.out).write_text(json.dumps(payload, indent=1))
    return rows


if __name__ == "__main__":
    main()
