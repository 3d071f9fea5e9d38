"""How much of the guided-search wall time is the loop itself, and how many model evaluations each method costs.

    python -m cdgs_gen.eval.benchmarks.loop_overhead [--windows 65] [--steps 50] [--candidates 10] [--max-resample 10]

A 65-window chain (the window count of a 512x4608 panorama at stride 8) with the paper's panorama settings. The
"model" is a fixed-cost stand-in: a small MLP over each window row, so its share of the time is measurable; the
overhead is everything outside the model calls (window split / merge, scheduler steps, renoising, Tweedie,
ranking, refill). Prints NFE (window evaluations), model calls, seconds and the overhead share per method.
"""

from __future__ import annotations

import time

import torch
from diffusers import DDIMScheduler
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.eval.benchmarks.common import benchmark_parser


class TimedMLP:
    """A stand-in window model with a cost per row; records the time spent inside it."""

    def __init__(self, width: int, channels: int, hidden: int = 512):
        g = torch.Generator().manual_seed(0)
        d = width * channels
        self.w1 = torch.randn(d, hidden, generator=g) / d**0.5
        self.w2 = torch.randn(hidden, d, generator=g) / hidden**0.5 * 0.1
        self.seconds = 0.0

    def __call__(self, windows, t, rows):
        start = time.perf_counter()
        flat = windows.reshape(windows.shape[0], -1)
        out = torch.tanh(flat @ self.w1) @ self.w2
        self.seconds += time.perf_counter() - start
        return out.reshape(windows.shape)


def measure(method: str, args) -> dict:
    scheduler = DDIMScheduler(clip_sample=False)
    scheduler.set_timesteps(args.steps)
    length = args.window + (args.windows - 1) * args.stride
    compositor = WindowCompositor({2: plan_windows(length, args.window, args.stride)})
    if method == "cdgs":  # the default search: windows in sequence, its own B
        config = CDGSConfig()
    elif method == "cdgs (paper)":
        config = CDGSConfig.paper_panorama(num_candidates=args.candidates, max_resample=args.max_resample)
    else:
        b = 1 if method == "multidiffusion" else args.candidates
        config = CDGSConfig(method=method, num_candidates=b, max_resample=args.max_resample)
    b = config.population
    model = TimedMLP(args.window, args.channels)
    gen = torch.Generator().manual_seed(0)
    latents = torch.randn(b, args.channels, length, generator=gen)
    start = time.perf_counter()
    result = guided_search(
        model,
        latents,
        ResamplingScheduler(scheduler),
        compositor,
        config,
        generator=gen,
        hooks=SearchHooks(progress_bar=lambda n: tqdm(total=n, disable=True)),
    )
    total = time.perf_counter() - start
    return {
        "nfe": result.stats.window_evals,
        "calls": result.stats.model_calls,
        "by_phase": dict(result.stats.by_phase),
        "seconds": total,
        "model_seconds": model.seconds,
        "overhead": 1 - model.seconds / total,
    }


def main(argv=None):
    parser = benchmark_parser(__doc__)
    parser.add_argument("--windows", type=int, default=65)
    parser.add_argument("--window", type=int, default=16, help="positions per window (default 16)")
    parser.add_argument("--stride", type=int, default=2)
    parser.add_argument("--channels", type=int, default=4)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--candidates", type=int, default=10)
    parser.add_argument("--max-resample", type=int, default=10)
    args = parser.parse_args(argv)
    rows = {m: measure(m, args) for m in ("multidiffusion", "resample", "cdgs (paper)", "cdgs")}
    base = rows["multidiffusion"]
    print(
        f"\n{args.windows}-window chain, T={args.steps}, U_T={args.max_resample}, B={args.candidates} "
        "(resample, cdgs (paper)); cdgs is the default search"
    )
    print(f"{'method':<16}{'NFE':>10}{'x MD':>8}{'calls':>8}{'seconds':>10}{'x MD':>8}{'overhead':>10}{'ms/call':>9}")
    for m, r in rows.items():
        print(
            f"{m:<16}{r['nfe']:>10}{r['nfe'] / base['nfe']:>8.1f}{r['calls']:>8}{r['seconds']:>10.2f}"
            f"{r['seconds'] / base['seconds']:>8.1f}{r['overhead']:>9.1%}"
            f"{1000 * (r['seconds'] - r['model_seconds']) / r['calls']:>9.2f}"
        )
    print(
        "overhead = wall time outside the model calls; ms/call = that overhead per model call (a real UNet call "
        "takes 50-1500 ms)"
    )
    print("NFE by phase (cdgs):", rows["cdgs"]["by_phase"])
    return rows


if __name__ == "__main__":
    main()
