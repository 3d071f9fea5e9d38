"""What every candidate of one search carries, seed by seed: the style switches the checker finds and what the
search's scores said about them.

    python -m cdgs_gen.eval.benchmarks.candidates_bench --variant smooth-flow-trained --world panorama --length 4 \
        --seeds 12 13 [--set inversion_depth=null --set inversion_steps=3] [--set harmonize_from=1] [--png out.png]

One pipeline call of the default search (with ``--set`` overrides: JSON values, as the CLI's ``--search``) on the
seeds named, on one world variant of :mod:`~cdgs_gen.eval.benchmarks.length_bench`. Per seed and final candidate:
whether every crop (stride 1) has one style and lies under the strict threshold, where the style changes (the crop
offsets along the composed axis), the worst crop's NLL against the strict threshold, and the largest per-window
curvature of the final ranking with its window. Per seed: over the sequential composition's prunes, the largest
curvature of the *best* candidate's newest window (what a prune sees when every candidate's newest window is bad),
so a switch that every prune let through shows as an ordinary value there.

This is the diagnosis behind the default inversion depth (README, docs/results.md): on the flow-trained panorama at
4x, with the previous 3-step inversion, seeds 12 and 13 switch style in every candidate while the best
candidate's newest window never curved more than 6.3 at any prune, as on the coherent seeds.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
import torch
from PIL import Image

import cdgs_gen.sequential as sequential
from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, seeded_generators
from cdgs_gen.eval.benchmarks.ranking_bench import final_scores_recorded
from cdgs_gen.eval.benchmarks.world_grid import VARIANTS, WORLDS, Runner, size_of
from cdgs_gen.synthetic import check_every_offset


@contextlib.contextmanager
def prune_scores_recorded():
    """Records the `(N,)` newest-window curvature of every sequential prune while the block runs (a list it
    yields); the prunes are unchanged."""
    recorded: list = []
    original = sequential.curvature

    def recording(*args, **kwargs):
        g = original(*args, **kwargs)
        recorded.append(g.detach().double().cpu())
        return g

    sequential.curvature = recording
    try:
        yield recorded
    finally:
        sequential.curvature = original


def report(
    runner: Runner, variant: str, world: str, mult: int, seeds: list[int], overrides: dict, png: Path | None = None
) -> list[dict]:
    """One call on ``seeds``; one dict per seed and final candidate. ``png`` (panoramas): the returned panoramas,
    decoded, one row per seed."""
    pipe, world_model, _, strict, _ = runner.world(world, variant)
    spec = WORLDS[world]
    config = CDGSConfig.full_search(**overrides)  # its every candidate rendered and ranked: what this report reads
    b = config.population
    kwargs = dict(
        num_inference_steps=spec["steps"],
        guidance_scale=1.0,
        output_type="latent",
        generator=seeded_generators(seeds, b),
        search=config,
        **size_of(world, mult),
    )
    if world == "video":
        kwargs["max_sequence_length"] = 32
    with final_scores_recorded() as final, prune_scores_recorded() as prunes:
        out = pipe([spec["prompt"]] * len(seeds), **kwargs)
    if png is not None and world == "panorama":
        with torch.no_grad():
            images = pipe.vae.decode(out.images.float()).sample.clamp(-1, 1)
        pixels = ((images + 1) * 127.5).round().byte().permute(0, 2, 3, 1).cpu().numpy()
        Image.fromarray(np.concatenate(list(pixels), axis=0)).save(png)
    clean, window_scores = final[0]
    rows = []
    for j, seed in enumerate(seeds):
        pruned = max((float(g[j * b : (j + 1) * b].min()) for g in prunes), default=float("nan"))
        for c in range(b):
            sample = clean[j * b + c].double()
            checked = check_every_offset(world_model, sample, spec["axis"], spec["window"], strict)
            changes = [i for i in range(1, len(checked.styles)) if checked.styles[i] != checked.styles[i - 1]]
            worst = max(range(len(checked.nll)), key=lambda i: checked.nll[i])
            g = window_scores[j * b + c]
            rows.append(
                {
                    "seed": seed,
                    "candidate": c,
                    "coherent": bool(checked.coherent),
                    "style_changes_at": changes,
                    "worst_nll_over_strict": checked.nll[worst] - strict,
                    "worst_crop": worst,
                    "final_max_curvature": float(g.max()),
                    "final_max_window": int(g.argmax()),
                    "largest_best_prune_curvature": pruned,
                }
            )
    return rows


def to_markdown(rows: list[dict], command: str) -> str:
    lines = [
        f"Command: `{command}`",
        "",
        "| seed | candidate | coherent | style changes at | worst crop NLL - strict (at) "
        "| final max curvature (window) | largest best-candidate prune curvature |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['candidate']} | {'yes' if r['coherent'] else 'no'} | "
            f"{r['style_changes_at'] or '-'} | "
            f"{r['worst_nll_over_strict']:+.1f} ({r['worst_crop']}) | {r['final_max_curvature']:.1f} "
            f"({r['final_max_window']}) | {r['largest_best_prune_curvature']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--variant", default="smooth-flow-trained", choices=list(VARIANTS))
    parser.add_argument("--world", default="panorama", choices=list(WORLDS))
    parser.add_argument("--length", type=int, default=4, choices=[1, 2, 4])
    parser.add_argument("--seeds", type=int, nargs="+", default=[12, 13])
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a search field (JSON value)")
    parser.add_argument("--png", type=Path, help="panoramas: write the returned panoramas here, one row per seed")
    args = parser.parse_args(argv)
    overrides = {}
    for item in args.set:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set takes KEY=VALUE, got {item!r}")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    rows = report(Runner(), args.variant, args.world, args.length, args.seeds, overrides, args.png)
    command = "python -m cdgs_gen.eval.benchmarks.candidates_bench " + " ".join(argv if argv is not None else [])
    print(to_markdown(rows, command.strip()))
    return rows


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
