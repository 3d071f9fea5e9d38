"""What a search costs and what it keeps: the default beside the full search (the default before stop 39) and the short
search, against multidiffusion, every world.

    python -m cdgs_gen.eval.benchmarks.cost_bench [--seeds 20] [--variants ...] [--worlds ...] [--lengths 1 2 4]
        [--rows default full_search short_search] [--set row:field=value ...] [--steps N] [--out runs/cost]
    python -m cdgs_gen.eval.benchmarks.cost_bench --summarize runs/a/results.json runs/b/results.json

Per world variant and length (:mod:`~cdgs_gen.eval.benchmarks.length_bench`'s worlds and checkers), one batched
pipeline call per row on the same seeds:

* ``default``: the package default (the population searches on 0.3 of the levels, the pass renders best first: the
  winner, and the next candidate only when the pass made the winner's score jump);
* ``full_search``: :meth:`CDGSConfig.full_search` (the population at every level, every candidate harmonised and
  ranked again);
* ``short_search``: :meth:`CDGSConfig.short_search` (as the default, its pass at U = 1 rendering the winner alone);
* ``multidiffusion``: the cost unit, one candidate (its window evaluations and its CPU seconds per sample).

Each cell gives one style / every crop in distribution (stride 1, strict) / decoded seam ratio (pooled; the world's
own lone samples' beside it in ``lone seam``), then window evaluations and CPU seconds as multiples of
multidiffusion's, measured in the same run (candidates batched, so seconds follow evaluations). ``--set
short_search:harmonize_resample=1`` changes one field of one row (``default`` likewise); ``--steps 28`` samples
every world on FLUX.1-dev's and SD3.5 large's 28 steps instead of its own (50 panorama, 30 video).

Writes results.json and results.md; prints the table.
"""

from __future__ import annotations

import sys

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
from cdgs_gen.resolve import _field_value

ROWS = ("default", "full_search", "short_search")
JUDGED = ("one_style", "every_offset", "seam", "lone_seam", "coherence")


def row_config(name: str, changes: dict) -> CDGSConfig:
    """The config of row ``name`` with ``changes`` (field -> value) on top."""
    return CDGSConfig.preset("panorama" if name == "default" else name, **changes)


def measure(runner: Runner, world: str, mult: int, variant: str, seeds: int, rows: dict) -> dict:
    """Every row on the same seeds, with multidiffusion's evaluations and seconds per sample as the unit."""
    md = runner.run(world, mult, single("multidiffusion"), seeds, variant=variant)
    out = {"multidiffusion": {k: md[k] for k in (*JUDGED, "nfe", "seconds")}}
    for name, config in rows.items():
        r = runner.run(world, mult, config, seeds, variant=variant)
        out[name] = {k: r[k] for k in (*JUDGED, "nfe", "nfe_by_phase", "seconds", "config")}
        out[name]["nfe_ratio"] = r["nfe"] / md["nfe"]
        out[name]["seconds_ratio"] = r["seconds"] / md["seconds"]
    return out


def to_markdown(results: dict) -> str:
    names = [n for n in results["row_names"] if n != "multidiffusion"]
    head = " | ".join(f"{n}: style / every offset / seam | NFE x MD | s x MD" for n in names)
    lines = [
        f"Command: `{results['command']}`",
        "",
        "Each row cell: one style / every crop in distribution (stride 1, strict) / decoded seam ratio (pooled), then "
        "window evaluations and CPU seconds per sample as multiples of multidiffusion's in the same run.",
        "",
        f"| world | length | lone seam | {head} |",
        "|---|---|---|" + "---|---|---|" * len(names),
    ]
    for key, by_length in results["rows"].items():
        for mult, r in by_length.items():
            cells = []
            for n in names:
                c = r[n]
                cells.append(
                    f"{c['one_style']:.2f} / {c['every_offset']:.2f} / {c['seam']:.2f} | {c['nfe_ratio']:.2f} | "
                    f"{c['seconds_ratio']:.2f}"
                )
            label = length_label(base_world(key), int(mult))
            lines.append(f"| {key} | {label} | {r[names[0]]['lone_seam']:.2f} | {' | '.join(cells)} |")
    return "\n".join(lines)


def parse_sets(items: list[str], rows: list[str]) -> dict[str, dict]:
    """``row:field=value`` items -> {row: {field: value}} (values read as JSON first)."""
    changes: dict[str, dict] = {r: {} for r in rows}
    for item in items:
        head, _, value = item.partition("=")
        row, _, field = head.partition(":")
        if row not in changes or not field or not value:
            raise ValueError(f"`--set` takes row:field=value with row one of {rows}, got {item!r}.")
        changes[row][field] = _field_value(field, value)
    return changes


def main(argv=None) -> dict:
    parser = world_grid_parser(__doc__, "runs/cost")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--set", dest="sets", nargs="*", default=[], metavar="ROW:FIELD=VALUE")
    args = parser.parse_args(argv)
    if args.summarize:
        merged = merge_saved(args.summarize)
        print(to_markdown(merged))
        return merged
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    try:
        changes = parse_sets(args.sets, args.rows)
        rows = {name: row_config(name, changes[name]) for name in args.rows}
    except (TypeError, ValueError) as error:
        parser.error(str(error))
    runner = Runner(lone=args.lone, steps=args.steps)
    given = argv if argv is not None else sys.argv[1:]
    results: dict = {"command": ("python -m cdgs_gen.eval.benchmarks.cost_bench " + " ".join(given)).strip()}
    results["row_names"] = ["multidiffusion", *args.rows]
    return run_world_grid(
        args,
        results,
        lambda world, mult, variant: measure(runner, world, mult, variant, args.seeds, rows),
        to_markdown,
    )


if __name__ == "__main__":
    main()
