"""Coherence against length and cost on the synthetic worlds: every method at 1x, 2x and 4x the default length.

    python -m cdgs_gen.eval.benchmarks.length_bench [--seeds 20] [--paper-seeds 8] [--out runs/length] [--quick]
        [--variants default smooth smooth-trained flow smooth-flow smooth-flow-trained]

Worlds and lengths (the demo models and checkers of :mod:`cdgs_gen.synthetic`; multimodal prompts), each in three
variants: ``default`` (today's worlds and shipped closed-form models), ``smooth`` (the noise floor's variance / 100,
the exact model of that world, built in process) and ``smooth-trained`` (networks of the real diffusers classes
trained on the smooth worlds, shipped), so every row is measured where a seam costs little, where it costs a lot,
and with a model that is not the exact score. ``flow`` and ``smooth-flow`` (by name only) are the default and smooth
worlds' exact models asked as flow-matching models (the velocity of the same mixture) on
``FlowMatchEulerDiscreteScheduler`` with shift 3, as SD3 and Wan sample; ``smooth-flow-trained`` the networks trained
as flow-matching models on the smooth worlds:

* panorama: 64 x 512 / 1024 / 2048 px (7 / 15 / 31 windows of 128 px at stride 64), T = 50;
* video: 49 / 97 / 193 frames (6 / 12 / 24 windows of 4 latent frames at stride 2), T = 30.

The main table, per world and length, all measured in one run (DDIM eta = 0, the pipelines' default; ``--paper-eta``
adds the paper's settings at eta = 1, as the synthetic benchmark runs them):

* ``multidiffusion``, ``spotdiffusion``, ``sequential`` (one candidate each, no resampling);
* ``cdgs (paper)``: :meth:`CDGSConfig.paper_panorama` / :meth:`~CDGSConfig.paper_video` (``--paper-seeds`` seeds:
  it is the slow one);
* ``cdgs``: the package default, ``CDGSConfig.panorama()`` / ``CDGSConfig.video()``;
* ``cdgs (parallel)``: the best search found that keeps every window in every model call (:func:`parallel_config`);
* at cdgs's NFE: ``best-of-N multidiffusion`` and ``best-of-N sequential`` (N candidates ranked by the same final
  curvature score; N from the *measured* cost of one candidate, so the window count comes from the plan), and
  ``sequential, resampled`` (one candidate, the budget spent on U = NFE ratio resampling iterations at every step);
* ``cdgs (no harmonisation)``: the previous default (the default with ``harmonize_from=1``).

Columns: ``coherent`` is the original checker (the plan's windows, 0.5 nats per value of margin); ``every offset``
judges every crop at stride 1 against the strict threshold, the larger of the world's 0.9999 quantile and the worst
of the same sampler's lone windows (``--lone`` of them: a composite is held to what its model does on one window);
``seam`` is :func:`~cdgs_gen.synthetic.seam_ratio` on the decoded outputs, pooled over seeds, beside the same
statistic of the world's lone samples (``lone seam`` in the header).
The mechanisms table (``--no-mechanisms`` skips it) switches each seam remedy on and off at 2x length on both
variants: the harmonisation pass (start level, U, stride, blend), reconstruction guidance instead of replacement
for the held positions, feathered overlap weights for multidiffusion, resampling at late levels only in the
sequential loop.

The ablation tables switch each idea on and off at 2x length (``--ablation-seeds``): on the paper's parallel search
(selection by window, the free disagreement score, short inversion, SpotDiffusion tiles, the global view, all of them)
and on the default (no pruning, no resampling, long inversion, more candidates). The geometry table compares two-,
four- and eight-fold overlap. Coherence is the checker's: one style throughout and every window in distribution.

Writes results.json, results.md and one Pareto figure per world (coherence against NFE, log axis). NFE counts window
evaluations per sample (a CFG pair once), every phase included (sampling, pruning, final ranking, global view).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, save_figure
from cdgs_gen.eval.benchmarks.world_grid import (  # noqa: F401  (re-exported: the benchmarks' shared names)
    CHECKER_AXIS,
    DEFAULT_VARIANTS,
    VARIANTS,
    WORLDS,
    Runner,
    base_world,
    default_config,
    length_label,
    merge_saved,
    run_world_grid,
    single,
    size_of,
    world_grid_parser,
    world_key,
)
from cdgs_gen.synthetic import PanoramaWorld, VideoWorld


def paper_config(world: str, **overrides) -> CDGSConfig:
    return (CDGSConfig.paper_panorama if world == "panorama" else CDGSConfig.paper_video)(**overrides)


def parallel_config(**overrides) -> CDGSConfig:
    """The best parallel search found (all windows in every model call): selection by window on the free
    disagreement score from the first step, the global view to half the schedule, U = 2, B = 4."""
    return CDGSConfig(
        method="cdgs",
        composition="overlap",
        num_candidates=4,
        max_resample=2,
        resample_schedule="constant",
        selection="window",
        prune_score="disagreement",
        exploration_end=0.0,
        global_view_end=0.5,
        **overrides,
    )


MAIN_ROWS = (
    "multidiffusion",
    "spotdiffusion",
    "sequential",
    "cdgs (paper)",
    "cdgs",
    "cdgs (no harmonisation)",
    "cdgs (parallel)",
    "best-of-N multidiffusion",
    "best-of-N sequential",
    "sequential, resampled",
)


def main_table(runner: Runner, world: str, mult: int, args, variant: str = "default") -> dict:
    rows: dict = {}

    def run(*a, **k):
        return runner.run(*a, variant=variant, **k)

    seeds = args.seeds
    wanted = set(MAIN_ROWS if getattr(args, "methods", None) is None else args.methods)
    # what a wanted row needs: multidiffusion is every row's cost unit; the budgeted baselines need the default's
    # cost and the single baseline they repeat
    if wanted & {"best-of-N multidiffusion", "best-of-N sequential", "sequential, resampled"}:
        wanted |= {"cdgs", "sequential"}
    wanted.add("multidiffusion")
    for name in ("multidiffusion", "spotdiffusion", "sequential"):
        if name in wanted:
            rows[name] = run(world, mult, single(name), seeds)
    if "cdgs (paper)" in wanted:
        rows["cdgs (paper)"] = run(world, mult, paper_config(world), args.paper_seeds)
    if args.paper_eta:  # the synthetic benchmark ran the paper's settings with stochastic DDIM steps
        rows["cdgs (paper, eta=1)"] = run(world, mult, paper_config(world), args.paper_seeds, eta=1.0)
    cdgs = default_config(world)
    if "cdgs" in wanted:
        rows["cdgs"] = run(world, mult, cdgs, seeds)
    if "cdgs (no harmonisation)" in wanted:
        rows["cdgs (no harmonisation)"] = run(world, mult, cdgs.replace(harmonize_from=1.0), seeds)
    if "cdgs (parallel)" in wanted:
        rows["cdgs (parallel)"] = run(world, mult, parallel_config(), seeds)
    steps = WORLDS[world]["steps"]
    ranked = cdgs.num_inversion_steps(steps)  # the final curvature ranking inverts every window this many steps
    for name, method in (("best-of-N multidiffusion", "multidiffusion"), ("best-of-N sequential", "sequential")):
        if name not in wanted:
            continue
        budget = rows["cdgs"]["nfe"]
        one = rows[method]["nfe"] * (1 + ranked / steps)  # one ranked candidate: sampling + its final score
        n = max(2, round(budget / one))
        config = CDGSConfig(
            method=method,
            num_candidates=n,
            max_resample=1,
            inversion_steps=cdgs.inversion_steps,
            final_scoring="always",
        )
        rows[name] = run(world, mult, config, seeds) | {"candidates": n}
    if "sequential, resampled" in wanted:
        u = max(1, round(rows["cdgs"]["nfe"] / rows["sequential"]["nfe"]))
        config = single("sequential").replace(max_resample=u, resample_schedule="constant")
        rows["sequential, resampled"] = run(world, mult, config, seeds) | {"max_resample": u}
    base = rows["multidiffusion"]
    for r in rows.values():
        r["nfe_ratio"] = r["nfe"] / base["nfe"]
        r["seconds_ratio"] = r["seconds"] / base["seconds"]
    return rows


def ablation_table(runner: Runner, world: str, mult: int, seeds: int) -> dict:
    """Each idea on its own and together, on the paper's parallel search and on the default."""
    paper = paper_config(world)
    parallel = {
        "paper (candidate selection, curvature P=T/2, U_T=10)": paper,
        "+ selection by window": paper.replace(selection="window"),
        "+ free disagreement score": paper.replace(prune_score="disagreement"),
        "+ short inversion (P=3)": paper.replace(inversion_steps=3),
        "+ SpotDiffusion tiles": paper.replace(composition="spot"),
        "+ global view (to 0.5)": paper.replace(global_view_end=0.5),
        "+ all of the above": paper.replace(
            selection="window", prune_score="disagreement", inversion_steps=3, composition="spot", global_view_end=0.5
        ),
        "window + disagreement, B=8, U=2, pruning from the start": paper.replace(
            selection="window",
            prune_score="disagreement",
            inversion_steps=3,
            num_candidates=8,
            max_resample=2,
            resample_schedule="constant",
            exploration_end=0.0,
        ),
    }
    default = default_config(world)
    sequential = {
        "default": default,
        "- pruning (best-of-B sequential)": default.replace(method="sequential", final_scoring="always"),
        "- pruning, one candidate": default.replace(method="sequential", num_candidates=1, num_outputs=1),
        "+ resampling (U=2 at every step)": default.replace(max_resample=2, resample_schedule="constant"),
        "long inversion (P=T/2)": default.replace(inversion_steps=None, inversion_fraction=0.5),
        "2x candidates": default.replace(num_candidates=2 * default.population),
    }
    out: dict = {"parallel": {}, "sequential": {}}
    for name, config in tqdm(parallel.items(), desc=f"{world} ablation (parallel)", leave=False):
        out["parallel"][name] = runner.run(world, mult, config, seeds)
    for name, config in tqdm(sequential.items(), desc=f"{world} ablation (sequential)", leave=False):
        out["sequential"][name] = runner.run(world, mult, config, seeds)
    md = runner.run(world, mult, single("multidiffusion"), seeds)
    for block in out.values():
        for r in block.values():
            r["nfe_ratio"] = r["nfe"] / md["nfe"]
    return out


def mechanisms_table(runner: Runner, world: str, mult: int, seeds: int, variant: str) -> dict:
    """Each seam remedy on and off, on one world variant: the harmonisation pass (its start, U, stride, blend),
    feathered weights for multidiffusion, RePaint-style resampling at late levels only in the sequential loop."""
    default = default_config(world)
    plan_stride = WORLDS[world]["stride"]
    rows = {
        "cdgs default": default,
        "- harmonisation (the previous default)": default.replace(harmonize_from=1.0),
        "harmonise from 0.5": default.replace(harmonize_from=0.5),
        "harmonise from 0.7": default.replace(harmonize_from=0.7),
        "harmonise from 0.8": default.replace(harmonize_from=0.8),
        "harmonise with U = 1": default.replace(harmonize_resample=1),
        "harmonise at the plan's stride": default.replace(harmonize_stride=plan_stride),
        "harmonise with uniform weights": default.replace(blend="uniform"),
        "no harmonisation, reconstruction guidance (w_r = 1)": default.replace(
            harmonize_from=1.0, held_positions="reconstruction"
        ),
        "no harmonisation, reconstruction guidance (w_r = 10)": default.replace(
            harmonize_from=1.0, held_positions="reconstruction", reconstruction_weight=10.0
        ),
        "reconstruction guidance (w_r = 1) and harmonisation": default.replace(held_positions="reconstruction"),
        "no harmonisation, resampling U = 3 late (from 0.7)": default.replace(
            harmonize_from=1.0, max_resample=3, resample_schedule="constant", resample_between=(0.7, 1.0)
        ),
        "multidiffusion": single("multidiffusion"),
        "multidiffusion, feathered": single("multidiffusion").replace(blend="feathered"),
        "sequential, resampled U = 5 late (from 0.6)": single("sequential").replace(
            max_resample=5, resample_schedule="constant", resample_between=(0.6, 1.0)
        ),
    }
    out = {}
    for name, config in tqdm(rows.items(), desc=f"{world} ({variant}) mechanisms", leave=False):
        out[name] = runner.run(world, mult, config, seeds, variant=variant)
    md = out["multidiffusion"]["nfe"]
    for r in out.values():
        r["nfe_ratio"] = r["nfe"] / md
    return out


def geometry_table(runner: Runner, mult: int, seeds: int) -> dict:
    """Panorama overlap: two-fold (stride = window / 2), four-fold and eight-fold (MultiDiffusion's stride 8 of 64)."""
    out = {}
    window = WORLDS["panorama"]["window"]
    for fold in (2, 4, 8):
        stride = window // fold
        md = runner.run("panorama", mult, single("multidiffusion"), seeds, stride=stride)
        cdgs = runner.run("panorama", mult, default_config("panorama"), seeds, stride=stride)
        out[f"{fold}-fold (stride {stride} of {window})"] = {"multidiffusion": md, "cdgs": cdgs}
    return out


def timing_table(runner: Runner, mult: int, seeds: int, worlds) -> dict:
    """Wall time of the default, the parallel search and the resampled sequential baseline (U=4, about the default's
    NFE) against multidiffusion's, in one quiet run (after a warm-up call)."""
    out: dict = {}
    for world in worlds:
        rows = {
            "multidiffusion": single("multidiffusion"),
            "cdgs": default_config(world),
            "cdgs (parallel)": parallel_config(),
            "sequential, resampled (U=4)": single("sequential").replace(max_resample=4, resample_schedule="constant"),
        }
        runner.run(world, mult, single("multidiffusion"), 2)  # warm-up
        out[world] = {name: runner.run(world, mult, config, seeds) for name, config in rows.items()}
        base = out[world]["multidiffusion"]["seconds"]
        print(f"\n{world} {length_label(world, mult)}: wall time per sample ({seeds} seeds in one batched call)")
        for name, r in out[world].items():
            print(
                f"  {name:<30} coherent {r['coherence']:.2f}  NFE {r['nfe']:>7.0f}  {r['seconds']:.3f} s  "
                f"x{r['seconds'] / base:.1f}"
            )
    return out


def _fmt_row(name: str, r: dict) -> str:
    return (
        f"| {name} | {r['coherence']:.2f} | {r['one_style']:.2f} | {r['every_offset']:.2f} | "
        f"{r['worst_over_strict']:+.2f} | {r['seam']:.2f} | {r['switches']:.2f} | {r['nfe']:.0f} | "
        f"{r['nfe_ratio']:.1f} | {r['seconds']:.3f} | {r.get('seconds_ratio', float('nan')):.1f} | {r['seeds']} |"
    )


HEADER = [
    "| method | coherent | one style | every offset | worst crop - strict (median, nats/value) | seam | switches | "
    "NFE / sample | x MD | s / sample | x MD | seeds |",
    "|---|---|---|---|---|---|---|---|---|---|---|---|",
]


def _calibration_line(results: dict, key: str) -> str:
    c = results.get("calibration", {}).get(key)
    if not c:
        return ""
    return (
        f"Lone windows of the same sampler: {c['lone_in_distribution']:.2f} under the world's 0.9999 quantile "
        f"(worst {c['lone_worst_minus_quantile']:+.2f} nats/value from it); strict threshold "
        f"{c['strict_threshold']:.3f}; lone samples' seam {c['lone_seam']:.2f}."
    )


def to_markdown(results: dict) -> str:
    lines = [f"Command: `{results['command']}`", ""]
    for world, per_length in results["main"].items():
        for mult, rows in per_length.items():
            lines += [f"### {world} {length_label(base_world(world), int(mult))} ({mult}x)", ""]
            lines += [_calibration_line(results, world), "", *HEADER]
            for name, r in rows.items():
                label = name
                if "candidates" in r:
                    label += f" (N={r['candidates']})"
                if "max_resample" in r:
                    label += f" (U={r['max_resample']})"
                lines.append(_fmt_row(label, r))
            lines.append("")
    for world, tables in results.get("ablation", {}).items():
        for kind, rows in tables.items():
            lines += [
                f"### ablation: {world} at {results['settings']['ablation_length']}x, {kind} search",
                "",
                "| setting | coherent | switches | NFE / sample | x MD | s / sample | seeds |",
                "|---|---|---|---|---|---|---|",
            ]
            for name, r in rows.items():
                lines.append(
                    f"| {name} | {r['coherence']:.2f} | {r['switches']:.2f} | {r['nfe']:.0f} | "
                    f"{r['nfe_ratio']:.1f} | {r['seconds']:.3f} | {r['seeds']} |"
                )
            lines.append("")
    for world, rows in results.get("mechanisms", {}).items():
        lines += [
            f"### mechanisms: {world} at {results['settings']['ablation_length']}x",
            "",
            _calibration_line(results, world),
            "",
            *HEADER,
        ]
        lines += [_fmt_row(name, r) for name, r in rows.items()]
        lines.append("")
    if results.get("geometry"):
        lines += [
            f"### geometry: panorama at {results['settings']['ablation_length']}x",
            "",
            "| overlap | MD coherent | MD NFE | cdgs coherent | cdgs switches | cdgs NFE |",
            "|---|---|---|---|---|---|",
        ]
        for name, r in results["geometry"].items():
            md, cd = r["multidiffusion"], r["cdgs"]
            lines.append(
                f"| {name} | {md['coherence']:.2f} | {md['nfe']:.0f} | {cd['coherence']:.2f} | {cd['switches']:.2f} | "
                f"{cd['nfe']:.0f} |"
            )
        lines.append("")
    return "\n".join(lines)


def pareto_figures(results: dict, out: Path) -> list[str]:
    """One PNG per world: a panel per length, coherence against NFE ratio (log), every method labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for world, per_length in results["main"].items():
        names = list(dict.fromkeys(name for rows in per_length.values() for name in rows))
        colours = {name: plt.cm.tab10(k % 10) for k, name in enumerate(names)}
        fig, axes = plt.subplots(1, len(per_length), figsize=(4.6 * len(per_length), 4.4), sharey=True, squeeze=False)
        for ax, (mult, rows) in zip(axes[0], per_length.items()):
            for k, (name, r) in enumerate(rows.items()):
                ax.scatter(r["nfe_ratio"], r["every_offset"], color=colours[name], s=45, zorder=3)
                ax.annotate(
                    f"{name} (seam {r['seam']:.2f})",
                    (r["nfe_ratio"], r["every_offset"]),
                    fontsize=6.5,
                    xytext=(4, -9 + 5 * (k % 4)),
                    textcoords="offset points",
                    color=colours[name],
                )
            ax.set_xscale("log")
            ax.axvline(10, color="grey", lw=0.6, ls="--")
            ax.axhline(0.9, color="grey", lw=0.6, ls="--")
            ax.set(
                xlabel="NFE / multidiffusion's (log)",
                title=f"{world} {length_label(base_world(world), int(mult))} ({mult}x)",
                ylim=(-0.05, 1.08),
                xlim=(0.3, 400),
            )
        axes[0][0].set_ylabel("one style and every crop in distribution (stride 1, strict)")
        # two lines: a one-length figure is narrower than the title on one line
        fig.suptitle(f"{world}: seamless coherence against cost\ndashed: the goal (>= 0.9 at <= 10x)", fontsize=9)
        path = out / f"pareto_{world.replace('/', '_')}.png"
        written.append(save_figure(fig, path, dpi=110))
    return written


def main(argv=None) -> dict:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--paper-seeds", type=int, default=8, help="seeds for the paper's (slow) settings")
    parser.add_argument("--ablation-seeds", type=int, default=8)
    parser.add_argument("--ablation-length", type=int, default=2, choices=[1, 2, 4])
    parser.add_argument("--lengths", type=int, nargs="+", default=[1, 2, 4], choices=[1, 2, 4])
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=list(WORLDS))
    parser.add_argument("--no-ablation", action="store_true")
    parser.add_argument("--no-mechanisms", action="store_true", help="skip the seam remedies table")
    parser.add_argument("--only-mechanisms", action="store_true", help="only the seam remedies table")
    parser.add_argument(
        "--methods",
        nargs="+",
        choices=MAIN_ROWS,
        help="only these rows of the main tables (and what they need: multidiffusion, the cost unit, always)",
    )
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--lone", type=int, default=64, help="lone windows that calibrate the strict threshold")
    parser.add_argument("--paper-eta", action="store_true", help="add the paper's settings with DDIM eta=1 (slow)")
    parser.add_argument("--out", type=Path, default=Path("runs/length"))
    parser.add_argument("--quick", action="store_true", help="2 seeds, 1x and 2x, no ablation (a smoke run)")
    parser.add_argument("--timing", action="store_true", help="only the wall-time table at 4x length (8 seeds)")
    parser.add_argument("--seam-costs", action="store_true", help="only the table of what a seam costs per world")
    parser.add_argument("--summarize", type=Path, nargs="+", help="print the summary tables of saved results.json")
    args = parser.parse_args(argv)
    if args.summarize:
        table = summary_markdown(args.summarize)
        print(table)
        return {"summary": table}
    if args.seam_costs:
        table = seam_cost_table()
        print(table)
        return {"seam_costs": table}
    if args.timing:
        return timing_table(Runner(), 4, 8, args.worlds)
    if args.quick:
        args.seeds = args.paper_seeds = args.ablation_seeds = 2
        args.lengths, args.no_ablation, args.no_mechanisms, args.lone = [1, 2], True, True, 8
    for name in ("seeds", "paper_seeds", "ablation_seeds"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    args.out.mkdir(parents=True, exist_ok=True)
    runner = Runner(lone=args.lone)
    given = argv if argv is not None else sys.argv[1:]
    command = "python -m cdgs_gen.eval.benchmarks.length_bench " + " ".join(given)
    results: dict = {"command": command.strip(), "settings": vars(args) | {"out": str(args.out)}, "main": {}}
    results["calibration"] = {}
    for variant in args.variants:
        for world in args.worlds:
            key = world_key(world, variant)
            results["calibration"][key] = runner.world(world, variant)[4]
            if args.only_mechanisms:
                continue
            results["main"][key] = {}
            for mult in tqdm(args.lengths, desc=key):
                results["main"][key][str(mult)] = main_table(runner, world, mult, args, variant)
                _checkpoint(args.out, results)
    if not args.no_mechanisms:
        results["mechanisms"] = {}
        for variant in args.variants:
            for world in args.worlds:
                key = world_key(world, variant)
                results["mechanisms"][key] = mechanisms_table(
                    runner, world, args.ablation_length, args.ablation_seeds, variant
                )
                _checkpoint(args.out, results)
    if not args.no_ablation and not args.only_mechanisms:
        results["ablation"] = {}
        for world in args.worlds:
            results["ablation"][world] = ablation_table(runner, world, args.ablation_length, args.ablation_seeds)
            _checkpoint(args.out, results)
        if "panorama" in args.worlds:
            results["geometry"] = geometry_table(runner, args.ablation_length, args.ablation_seeds)
    results["figures"] = pareto_figures(results, args.out)
    table = to_markdown(results)
    (args.out / "results.md").write_text(table)
    (args.out / "results.json").write_text(json.dumps(results, indent=2, default=str))
    print(table)
    print("wrote:", ", ".join([str(args.out / "results.json"), str(args.out / "results.md"), *results["figures"]]))
    return results


def seam_cost_table() -> str:
    """What a seam costs on each world: a step over half a window (:func:`~cdgs_gen.synthetic.seam_cost`)."""
    from cdgs_gen.synthetic import seam_cost

    lines = [
        "| world | noise floor (std) | step | nats per value | nats per window | seamed windows under the 0.9999 "
        "quantile |",
        "|---|---|---|---|---|---|",
    ]
    for name, world, axis, window in (
        ("panorama", PanoramaWorld(), 2, 16),
        ("panorama, smooth", PanoramaWorld().smooth(), 2, 16),
        ("video", VideoWorld(), 0, 4),
        ("video, smooth", VideoWorld().smooth(), 0, 4),
    ):
        for jump in (0.01, 0.047, 0.1):
            c = seam_cost(world, axis, window, jump)
            lines.append(
                f"| {name} | {world.noise_std:.3f} | {jump} | {c['nats_per_value']:.3f} | "
                f"{c['nats_per_window']:.0f} | {c['in_distribution']:.2f} |"
            )
    return "\n".join(lines)


SUMMARY_ROWS = (
    "cdgs",
    "cdgs (no harmonisation)",
    "sequential, resampled",
    "best-of-N sequential",
    "cdgs (parallel)",
    "cdgs (paper)",
    "best-of-N multidiffusion",
    "multidiffusion",
)


def summary_markdown(paths: list[Path]) -> str:
    """One table per world and length from saved results (``results.json`` or ``results.partial.json``, several
    merged): per variant, the old checker's coherence, every offset (strict) and the decoded seam ratio, and NFE."""
    merged: dict = {"main": {}, "calibration": {}}
    for path in paths:
        data = json.loads(Path(path).read_text())
        merged["main"].update(data.get("main", {}))
        merged["calibration"].update(data.get("calibration", {}))
    lines = []
    for world in WORLDS:
        keys = [world_key(world, v) for v in VARIANTS if world_key(world, v) in merged["main"]]
        lengths = sorted({m for k in keys for m in merged["main"][k]}, key=int)
        for mult in lengths:
            head = " | ".join(f"{k}: coherent / every offset / seam" for k in keys)
            lones = ", ".join(f"{k} {merged['calibration'][k]['lone_seam']:.2f}" for k in keys)
            lines += [
                f"**{world} {length_label(world, int(mult))}** (lone samples' seam: {lones})",
                "",
                f"| method | {head} | NFE x MD |",
                "|---|" + "---|" * (len(keys) + 1),
            ]
            for name in SUMMARY_ROWS:
                cells, ratio = [], None
                for k in keys:
                    r = merged["main"][k].get(mult, {}).get(name)
                    cells.append(
                        "-" if r is None else f"{r['coherence']:.2f} / {r['every_offset']:.2f} / {r['seam']:.2f}"
                    )
                    ratio = ratio if r is None else r["nfe_ratio"]
                lines.append(f"| {name} | " + " | ".join(cells) + f" | {ratio:.1f} |")
            lines.append("")
    return "\n".join(lines)


def _checkpoint(out: Path, results: dict) -> None:
    (out / "results.partial.json").write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
