"""The paper's toy chain: success rate against horizon for multidiffusion / resample / cdgs.

    python -m cdgs_gen.eval.benchmarks.toy_chain [--trials 100] [--horizons 4 7 10 15 20] [--json out.json] \
        [--plot out.png] [--methods ...] [--set "short:field=value" ...]

Exact-score pair factors (see :mod:`cdgs_gen.toy.chain`), cosine schedule, T=50 DDIM with eta=1, start and goal
anchored at 0. A trial succeeds when every middle value is within 0.3 of +-0.75 with one sign throughout and both
ends within 0.6 of 0. Prints success, window evaluations (NFE) per plan and wall seconds per method and horizon.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch
from diffusers import DDIMScheduler
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, guided_search
from cdgs_gen.eval.benchmarks.common import benchmark_parser
from cdgs_gen.few_steps import at_steps
from cdgs_gen.toy import ToyChain

# name -> config. "cdgs (paper)" is the paper's panorama table (k_e=0.2, k_p=0.5, U_T=10, P=T/2); "cdgs-end" the toy
# appendix's setting: prune until the end with U_T=30, and invert only the first 10% of the schedule (P=5); "cdgs" the
# package default (windows in sequence on 0.3 of the levels, B=4, K=2, the pass rendering best first); "full" the
# default before stop 39 (CDGSConfig.full_search); "short" CDGSConfig.short_search (``--set short:field=value``
# changes one of its fields, any row likewise).
METHODS: dict[str, dict] = {
    "multidiffusion": {"method": "multidiffusion", "num_candidates": 1},
    "resample": {"method": "resample", "num_candidates": 1},
    "sequential": {"method": "sequential", "num_candidates": 1},
    "cdgs (paper)": {"preset": "paper_panorama"},
    "cdgs-end": {"preset": "paper_panorama", "pruning_end": 1.0, "max_resample": 30, "inversion_steps": 5},
    "cdgs": {"preset": "panorama"},
    "full": {"preset": "full_search"},
    "short": {"preset": "short_search"},
}


def _quiet(total):
    return tqdm(total=total, disable=True)


def run_chain(horizon: int, overrides: dict, trials: int, seed: int, steps: int = 50) -> dict:
    """Runs ``trials`` independent chains (each with its own population) in one batched search."""
    scheduler = DDIMScheduler(beta_schedule="squaredcos_cap_v2", clip_sample=False)
    scheduler.set_timesteps(steps)
    chain = ToyChain(horizon)
    overrides = dict(overrides)
    # the config as a pipeline runs it on this schedule (the default's one-level score: cdgs_gen.few_steps)
    config = at_steps(CDGSConfig.preset(overrides.pop("preset", "panorama"), **overrides), steps)
    compositor = chain.compositor()
    generator = torch.Generator().manual_seed(seed)
    noise = torch.randn(trials * config.population, horizon, generator=generator, dtype=torch.float64)
    start = time.perf_counter()
    result = guided_search(
        chain.denoiser(scheduler.alphas_cumprod),
        noise,
        ResamplingScheduler(scheduler),
        compositor,
        config.replace(eta=1.0),
        generator=generator,
        anchors=chain.anchors(),
        hooks=SearchHooks(progress_bar=_quiet),
    )
    seconds = time.perf_counter() - start
    success = chain.success(result.latents)
    return {
        "success_rate": success.float().mean().item(),
        "nfe_per_plan": result.stats.window_evals / trials,
        "seconds_per_plan": seconds / trials,
        "seconds_total": seconds,
        "plans": result.latents[:8].tolist(),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--trials", type=int, default=100, help="chains per method and horizon (default 100)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[4, 7, 10, 15, 20])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write the numbers here")
    parser.add_argument("--plot", type=Path, default=Path("toy_chain.png"), help="PNG plot path ('' to skip)")
    parser.add_argument("--set", dest="sets", nargs="*", default=[], metavar="ROW:FIELD=VALUE")
    args = parser.parse_args(argv)
    from cdgs_gen.eval.benchmarks.cost_bench import parse_sets

    try:
        changes = parse_sets(args.sets, list(METHODS))
    except (TypeError, ValueError) as error:
        parser.error(str(error))
    methods = {name: {**METHODS[name], **changes[name]} for name in METHODS}
    if args.trials < 1:
        parser.error(f"--trials must be >= 1, got {args.trials}")
    if any(h < 3 for h in args.horizons):
        parser.error(f"--horizons must all be >= 3, got {args.horizons}")

    results: dict[str, dict[int, dict]] = {m: {} for m in args.methods}
    jobs = [(m, h) for m in args.methods for h in args.horizons]
    for method, horizon in tqdm(jobs, desc="toy chain"):
        results[method][horizon] = run_chain(horizon, methods[method], args.trials, args.seed)

    header = f"{'method':<16}" + "".join(f"{'H=' + str(h):>9}" for h in args.horizons)
    print(f"\nsuccess rate over {args.trials} chains (T=50 DDIM eta=1)")
    print(header)
    for method in args.methods:
        print(f"{method:<16}" + "".join(f"{results[method][h]['success_rate']:>9.2f}" for h in args.horizons))
    h_max = max(args.horizons)
    base = results[args.methods[0]][h_max]
    print(f"\ncost per plan at H={h_max} (ratio to {args.methods[0]})")
    print(f"{'method':<16}{'NFE':>12}{'x':>8}{'seconds':>12}{'x':>8}")
    for method in args.methods:
        r = results[method][h_max]
        print(
            f"{method:<16}{r['nfe_per_plan']:>12.0f}{r['nfe_per_plan'] / base['nfe_per_plan']:>8.1f}"
            f"{r['seconds_per_plan']:>12.5f}{r['seconds_per_plan'] / base['seconds_per_plan']:>8.1f}"
        )

    payload = {
        "settings": {"trials": args.trials, "seed": args.seed, "steps": 50, "eta": 1.0, "methods": methods},
        "results": {
            m: {str(h): {k: v for k, v in r.items() if k != "plans"} for h, r in by_h.items()}
            for m, by_h in results.items()
        },
    }
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=2))
    if args.plot and str(args.plot) not in ("", "."):
        _plot(results, args.horizons, args.plot)
    return payload


def _plot(results, horizons, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_rate, ax_plans) = plt.subplots(1, 2, figsize=(11, 4))
    for method, by_h in results.items():
        ax_rate.plot(horizons, [by_h[h]["success_rate"] for h in horizons], marker="o", label=method)
    ax_rate.set(xlabel="horizon H", ylabel="success rate", ylim=(-0.02, 1.02), title="toy chain: coherent plans")
    ax_rate.legend()
    h_max = max(horizons)
    for k, (method, by_h) in enumerate(results.items()):
        for j, plan in enumerate(by_h[h_max]["plans"][:4]):
            ax_plans.plot(range(1, h_max + 1), plan, color=f"C{k}", alpha=0.7, label=method if j == 0 else None)
    ax_plans.axhline(0.75, color="grey", lw=0.5)
    ax_plans.axhline(-0.75, color="grey", lw=0.5)
    ax_plans.set(xlabel="variable index", ylabel="value", title=f"sample plans at H={h_max}")
    ax_plans.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"plot: {path}")


if __name__ == "__main__":
    main()
