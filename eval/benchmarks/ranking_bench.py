"""How the final ranking aggregates a candidate's window scores, ``sum`` against ``max``, on the same candidates.

    python -m cdgs_gen.eval.benchmarks.ranking_bench [--seeds 20] [--variants ...] [--worlds ...] [--lengths 1 2 4]
        [--out runs/ranking]
    python -m cdgs_gen.eval.benchmarks.ranking_bench --summarize runs/a/results.json runs/b/results.json

The default search ends by ranking its B candidates by the inversion curvature of their windows (Eq. 4) and returns
the best. Sampling does not depend on how the window scores are aggregated (the sequential prunes add the newest
window's curvature to each candidate's running sum either way), so one run per world, length and seed set gives the
population both rankings choose from: the final ranking's per-window scores are recorded (the same call the search
makes), each aggregation picks its candidate per prompt, and the two picks are judged by the checkers of
:mod:`~cdgs_gen.eval.benchmarks.length_bench` (one style, every crop in distribution at stride 1, decoded seam).

Why it matters: coherence is a weakest-link property (one crop out of distribution, one style switch, fails a
sample), and a sum over M windows dilutes one bad window's excess in the noise of the M - 1 good ones, a noise that
grows as sqrt(M) with the length while the bad window's excess does not. A trained network's curvature is a noisier
score than an exact model's, which is where the sum ranking was seen to return a switched candidate while a coherent
one was in the population.

Writes results.json and results.md; prints the table.
"""

from __future__ import annotations

import contextlib
import sys

import torch

import cdgs_gen.population as population
from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.world_grid import (
    Runner,
    base_world,
    length_label,
    merge_saved,
    run_world_grid,
    single,
    world_grid_parser,
)

AGGREGATIONS = ("sum", "max")


@contextlib.contextmanager
def final_scores_recorded():
    """Records ``(candidates, per-window scores)`` of every final ranking while the block runs (a list it yields);
    the ranking itself is unchanged."""
    recorded: list = []
    original = population.score_candidates

    def recording(predict, clean, scheduler, compositor, config, phase="prune", per_window=False):
        if phase != "final" or per_window:
            return original(predict, clean, scheduler, compositor, config, phase, per_window)
        g = original(predict, clean, scheduler, compositor, config, phase, per_window=True)
        recorded.append((clean.detach().cpu(), g.detach().cpu()))
        return population.aggregate_scores(g, config.score_aggregation)

    population.score_candidates = recording
    try:
        yield recorded
    finally:
        population.score_candidates = original


def picks(clean: torch.Tensor, window_scores: torch.Tensor, population_size: int, aggregation: str) -> torch.Tensor:
    """The candidate each prompt's ranking returns under ``aggregation``: `(G * B, *S)`, `(G * B, M)` -> `(G, *S)`."""
    scores = population.aggregate_scores(window_scores.double(), aggregation).reshape(-1, population_size)
    best = scores.argmin(dim=1) + torch.arange(scores.shape[0]) * population_size
    return clean[best]


def compare(runner: Runner, world: str, mult: int, variant: str, seeds: int) -> dict:
    """One run of the full search (:meth:`CDGSConfig.full_search`, the default before stop 39: the one whose final
    ranking inverts every harmonised candidate) on ``seeds`` prompts (:meth:`Runner.run`, which judges its own
    pick); the other aggregation's pick from the same candidates judged beside it."""
    config = CDGSConfig.full_search()
    with final_scores_recorded() as recorded:
        result = runner.run(world, mult, config, seeds, variant=variant)
    if len(recorded) != 1:
        raise RuntimeError(f"expected one final ranking, saw {len(recorded)}")
    clean, window_scores = recorded[0]
    # multidiffusion's count is the cost unit; it does not depend on the seed
    md = runner.run(world, mult, single("multidiffusion"), 1, variant=variant)["nfe"]
    own = config.score_aggregation
    row = {
        "default": own,
        "windows": int(window_scores.shape[1]),
        "nfe": result["nfe"],
        "nfe_ratio": result["nfe"] / md,
        "seconds": result["seconds"],
        "seeds": seeds,
        "config": result["config"],
    }
    judged = ("coherence", "switches", "worst_nll", "one_style", "every_offset", "worst_over_strict", "seam")
    chosen = {a: picks(clean, window_scores, config.population, a) for a in AGGREGATIONS}
    for aggregation, samples in chosen.items():
        judge = result if aggregation == own else runner.judge(world, variant, samples)
        row[aggregation] = {k: judge[k] for k in (*judged, "lone_seam")}
    # how often the two rankings return different candidates
    row["differ"] = float((chosen["sum"] != chosen["max"]).flatten(1).any(dim=1).double().mean())
    return row


def to_markdown(results: dict) -> str:
    lines = [
        f"Command: `{results['command']}`",
        "",
        "Each cell: one style / every crop in distribution (stride 1, strict) / decoded seam ratio of the candidate "
        "the ranking returns; `differ`: how often the two rankings return different candidates.",
        "",
        "| world | length | windows | sum | max | differ | NFE x MD |",
        "|---|---|---|---|---|---|---|",
    ]
    for key, by_length in results["rows"].items():
        for mult, r in by_length.items():
            cells = [
                f"{r[a]['one_style']:.2f} / {r[a]['every_offset']:.2f} / {r[a]['seam']:.2f}" for a in AGGREGATIONS
            ]
            world = base_world(key)
            lines.append(
                f"| {key} | {length_label(world, int(mult))} | {r['windows']} | {' | '.join(cells)} | "
                f"{r['differ']:.2f} | {r['nfe_ratio']:.1f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = world_grid_parser(__doc__, "runs/ranking")
    args = parser.parse_args(argv)
    if args.summarize:
        merged = merge_saved(args.summarize)
        print(to_markdown(merged))
        return merged
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    runner = Runner(lone=args.lone, steps=args.steps)
    given = argv if argv is not None else sys.argv[1:]
    results: dict = {"command": ("python -m cdgs_gen.eval.benchmarks.ranking_bench " + " ".join(given)).strip()}
    return run_world_grid(
        args, results, lambda world, mult, variant: compare(runner, world, mult, variant, args.seeds), to_markdown
    )


if __name__ == "__main__":
    main()
