"""Seconds, UNet window-evaluations and peak memory per panorama for each method, side by side in one run.

    python -m cdgs_gen.eval.benchmarks.panorama_bench                      # tiny random-weight SD on CPU (seconds)
    python -m cdgs_gen.eval.benchmarks.panorama_bench --architecture sd2-base --device cuda --dtype float16 \\
        --height 512 --width 4608 --steps 50 --candidates 10   # SD 2 base architecture, random weights, on a GPU
    python -m cdgs_gen.eval.benchmarks.panorama_bench --count-only
        # window evaluations at 512x4608 with SD 2 base windows, then FLUX.1 / SD3.5 plans at 1024x4096
    python -m cdgs_gen.eval.benchmarks.panorama_bench --one-window
        # one full-size SD 2 base window, timed; table priced

Random weights: the numbers measure the search's cost structure (model evaluations, time per evaluation, where the
time goes, memory), not image quality. A window evaluation is one window through the UNet with both CFG branches.
Each method runs in a fresh process on CPU (so peak RSS is its own); on CUDA peak memory is
``torch.cuda.max_memory_allocated`` after a reset. SyncDiffusion uses a random-backbone LPIPS-VGG (same cost as the
real one).
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import resource
import tempfile
import time
from pathlib import Path

import torch

from cdgs_gen import CDGSConfig, SearchHooks
from cdgs_gen.eval.benchmarks.common import benchmark_parser
from cdgs_gen.testing import load_checkpoint_config

METHODS = ("multidiffusion", "spotdiffusion", "sequential", "syncdiffusion", "resample", "cdgs", "cdgs-paper")


def sd2_base_components(folder: Path) -> dict:
    """Stable Diffusion 2 base architecture (UNet, VAE, 23-layer 1024-wide text encoder) with random weights."""
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    from cdgs_gen.testing.tiny_components import build_clip_tokenizer

    tokenizer = build_clip_tokenizer(folder / "tokenizer")
    tokenizer.model_max_length = 77
    checkpoint = load_checkpoint_config("sd2_base")
    unet = UNet2DConditionModel.from_config(checkpoint["unet"])
    vae = AutoencoderKL.from_config(checkpoint["vae"])
    text_encoder = CLIPTextModel(
        CLIPTextConfig(
            hidden_size=1024,
            intermediate_size=4096,
            num_attention_heads=16,
            num_hidden_layers=23,
            hidden_act="gelu",
            vocab_size=len(tokenizer),
            max_position_embeddings=77,
            projection_dim=512,
            bos_token_id=len(tokenizer) - 2,
            eos_token_id=len(tokenizer) - 1,
            pad_token_id=len(tokenizer) - 1,
        )
    )
    from cdgs_gen.pipelines.call import scheduler_from_config

    scheduler = scheduler_from_config("ddim", checkpoint["scheduler"])  # the shipped PNDM, as the pipeline swaps it
    return {
        "unet": unet.eval(),
        "vae": vae.eval(),
        "text_encoder": text_encoder.eval(),
        "tokenizer": tokenizer,
        "scheduler": scheduler,
        "safety_checker": None,
        "feature_extractor": None,
        "image_encoder": None,
        "requires_safety_checker": False,
    }


def build_pipeline(args):
    from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
    from cdgs_gen.testing.tiny_components import tiny_sd_components

    with tempfile.TemporaryDirectory() as tmp:
        build = sd2_base_components if args.architecture == "sd2-base" else tiny_sd_components
        pipe = CDGSPanoramaPipeline(**build(Path(tmp)))
    pipe.to(device=args.device, dtype=getattr(torch, args.dtype))
    pipe.set_progress_bar_config(disable=True)
    return pipe


def measure(method: str, args) -> dict:
    import lpips

    pipe = build_pipeline(args)
    cuda = args.device.startswith("cuda")
    unet_seconds = [0.0]
    forward = pipe.unet.forward

    def timed(*a, **k):
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        out = forward(*a, **k)
        if cuda:
            torch.cuda.synchronize()
        unet_seconds[0] += time.perf_counter() - start
        return out

    pipe.unet.forward = timed
    kwargs = {"method": method, "stride": args.stride}
    if method in ("multidiffusion", "syncdiffusion", "spotdiffusion", "sequential"):
        kwargs["num_candidates"] = 1
    if method == "resample":
        kwargs.update(num_candidates=1, max_resample=args.max_resample)
    if method == "syncdiffusion":
        kwargs.update(sync_lpips=lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False), stride=args.sync_stride)
    if method == "cdgs-paper":
        kwargs.update(
            method="cdgs",
            search=CDGSConfig.paper_panorama(num_candidates=args.candidates, max_resample=args.max_resample),
        )
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    start = time.perf_counter()
    out = pipe(
        "a panorama",
        height=args.height,
        width=args.width,
        num_inference_steps=args.steps,
        output_type=args.output_type,
        max_batch_windows=args.max_batch_windows,
        generator=torch.Generator(args.device).manual_seed(0),
        **kwargs,
    )
    if cuda:
        torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated() if cuda else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    return {
        "seconds": seconds,
        "unet_seconds": unet_seconds[0],
        "evals": out.window_evaluations,
        "peak_bytes": peak,
        "rss_before_bytes": rss_before * 1024,
    }


def count_window_evaluations(config, latent_height: int, latent_width: int, window: int, stride: int, steps: int):
    """UNet window-evaluations of one panorama per phase, counted by the real search loop on the real window plan with
    a free stand-in model (the count depends on the plan, the schedule and the search settings, not on the UNet)."""
    from diffusers import DDIMScheduler
    from tqdm.auto import tqdm

    from cdgs_gen import ResamplingScheduler, guided_search
    from cdgs_gen.pipelines.panorama_body import panorama_compositor

    scheduler = DDIMScheduler(
        beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear", clip_sample=False, set_alpha_to_one=False
    )
    scheduler.set_timesteps(steps)
    compositor = panorama_compositor(latent_height, latent_width, window, stride, False, None)
    latents = torch.randn(
        config.population, 4, latent_height, latent_width, generator=torch.Generator().manual_seed(0)
    )

    def free_model(windows, t, rows):
        return 0.1 * windows

    result = guided_search(
        free_model,
        latents,
        ResamplingScheduler(scheduler),
        compositor,
        config,
        generator=torch.Generator().manual_seed(1),
        hooks=SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True)),
    )
    return compositor.num_windows, dict(result.stats.by_phase)


def count_only(args) -> dict:
    """The table at the real size: 512x4608 px (latent 64 x 576), SD 2 base's 64-px latent windows, T = 50."""
    height, width, window, steps = args.height // 8, args.width // 8, 64, args.steps
    rows = {
        "multidiffusion, stride 8 (diffusers')": (CDGSConfig(method="multidiffusion", num_candidates=1), 8),
        "multidiffusion, stride 32": (CDGSConfig(method="multidiffusion", num_candidates=1), 32),
        "spotdiffusion (64-px tiles)": (CDGSConfig(method="spotdiffusion", num_candidates=1), 32),
        "sequential, stride 32": (CDGSConfig(method="sequential", num_candidates=1), 32),
        "cdgs (default), stride 32": (CDGSConfig.panorama(), 32),
        "cdgs (paper), stride 8": (CDGSConfig.paper_panorama(), 8),
        "cdgs (paper), stride 32": (CDGSConfig.paper_panorama(), 32),
    }
    counted = {}
    for name, (config, stride) in rows.items():
        counted[name] = count_window_evaluations(config, height, width, window, stride, steps)
    base8 = sum(counted["multidiffusion, stride 8 (diffusers')"][1].values())
    base32 = sum(counted["multidiffusion, stride 32"][1].values())
    print(
        f"\nUNet window-evaluations per panorama, {args.height}x{args.width} px, SD 2 base windows (64 latent px), "
        f"T={steps}"
    )
    print(f"{'method':<40}{'windows':>8}{'evals':>10}{'x MD s8':>9}{'x MD s32':>10}  by phase")
    for name, (windows, phases) in counted.items():
        total = sum(phases.values())
        print(f"{name:<40}{windows:>8}{total:>10}{total / base8:>9.2f}{total / base32:>10.2f}  {phases}")
    return counted


def one_window(args) -> dict:
    """One full-size window evaluation of SD 2 base (random weights, the shipped UNet config): a 64 x 64 latent window
    with both CFG branches (UNet batch 2), timed over ``--repeats`` calls after one warm-up; with the count table's
    evaluations it prices each method at 512x4608 on this device."""
    from diffusers import UNet2DConditionModel

    dtype = getattr(torch, args.dtype)
    torch.manual_seed(0)
    unet = UNet2DConditionModel.from_config(load_checkpoint_config("sd2_base")["unet"]).to(args.device, dtype).eval()
    params = sum(p.numel() for p in unet.parameters())
    window = torch.randn(2, 4, 64, 64, device=args.device, dtype=dtype)
    text = torch.randn(2, 77, 1024, device=args.device, dtype=dtype)
    t = torch.tensor(500, device=args.device)

    def call():
        with torch.no_grad():
            unet(window, t, encoder_hidden_states=text, return_dict=False)
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    call()
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    per_eval = sorted(times)[len(times) // 2]
    print(
        f"\nSD 2 base UNet ({params / 1e6:.1f} M parameters, random weights), one 64x64 latent window with both CFG "
        f"branches, {args.dtype} on {args.device}: {per_eval:.3f} s per window evaluation (median of {args.repeats})"
    )
    return {"parameters": params, "seconds_per_window_evaluation": per_eval, "device": args.device}


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--architecture", choices=["tiny", "sd2-base"], default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=768)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--candidates", type=int, default=4)
    parser.add_argument("--max-resample", type=int, default=4)
    parser.add_argument("--stride", type=int, default=None, help="latent px between windows (default window / 2)")
    parser.add_argument("--sync-stride", type=int, default=16, help="SyncDiffusion's recommended stride")
    parser.add_argument("--max-batch-windows", type=int, default=None)
    parser.add_argument("--output-type", default="latent", choices=["latent", "pil"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--count-only", action="store_true", help="count window evaluations at the real size only")
    parser.add_argument(
        "--one-window",
        action="store_true",
        help="time one full-size SD 2 base window evaluation, then price the table",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed calls for --one-window")
    args = parser.parse_args(argv)
    if args.one_window:
        timing = one_window(args)
        args.height, args.width, args.steps = 512, 4608, 50
        counted = count_only(args)
        print(f"\nseconds per panorama at {timing['seconds_per_window_evaluation']:.3f} s per window evaluation:")
        for name, (_, phases) in counted.items():
            print(f"{name:<40}{sum(phases.values()) * timing['seconds_per_window_evaluation']:>10.0f} s")
        return {"timing": timing, "counted": counted}
    if args.count_only:
        if argv is None or "--width" not in argv:
            args.height, args.width, args.steps = 512, 4608, 50
        counted = count_only(args)
        from cdgs_gen.eval.benchmarks.family_plans import panorama_plans, print_plans

        print_plans(panorama_plans(), "Flow-matching panoramas at their real default sizes (window evaluations)")
        return counted
    rows = {}
    for method in args.methods:
        if args.device == "cpu":  # a fresh process per method, so its peak RSS is its own
            ctx = multiprocessing.get_context("spawn")
            with concurrent.futures.ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                rows[method] = pool.submit(measure, method, args).result()
        else:
            rows[method] = measure(method, args)
    base = rows[args.methods[0]]
    base_evals = sum(base["evals"].values())
    print(
        f"\n{args.architecture} SD ({args.dtype}, {args.device}), {args.height}x{args.width} px, T={args.steps}, "
        f"stride {args.stride} (sync {args.sync_stride}), B={args.candidates}, U_T={args.max_resample}"
    )
    mem = "peak GiB" if args.device != "cpu" else "peak RSS GiB"
    print(f"{'method':<16}{'window evals':>14}{'x':>7}{'seconds':>10}{'x':>7}{'in UNet':>9}{mem:>14}  evals by phase")
    for method, r in rows.items():
        evals = sum(r["evals"].values())
        print(
            f"{method:<16}{evals:>14}{evals / base_evals:>7.1f}{r['seconds']:>10.2f}"
            f"{r['seconds'] / base['seconds']:>7.1f}{r['unet_seconds'] / r['seconds']:>9.0%}"
            f"{r['peak_bytes'] / 2**30:>14.2f}  {r['evals']}"
        )
    print(
        f"ratios (x) are to {args.methods[0]}; 'in UNet' is the share of wall time inside UNet forward calls "
        "(syncdiffusion's backward through UNet and VAE is outside it); cdgs is the default search, cdgs-paper "
        "the paper's (B and U_T from --candidates / --max-resample)",
    )
    return rows


if __name__ == "__main__":
    main()
