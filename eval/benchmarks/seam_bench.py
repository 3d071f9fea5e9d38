"""The seam measure with enough seeds to read it to a few percent: the default against the previous default (no
harmonisation) at 2x length on the smooth worlds, exact and trained models, two independent seed sets.

    python -m cdgs_gen.eval.benchmarks.seam_bench [--seeds 32] [--kinds panorama video] [--models exact trained]
        [--rows default pass-grid inversion] [--seed-sets 2] [--first-seed-set 0] [--set field=value ...]

The seam ratio of one sample is noisy (a 1024-px panorama has 15 window boundaries), so the length benchmark's
6-seed values move by +-0.2 between seed sets; this script pools 32 samples per seed set and prints, per row, the
pooled ratio (difference energy at the plan's window boundaries over elsewhere, on latents: the demo VAEs are
linear, so the decoded ratio is the same to 0.01), the per-sample median, the fraction of samples whose every crop
(stride 1) is under the world's 0.9999 quantile, and the same statistics of the world's own samples. With two seed
sets a third row per method pools every sample of both: one set's pooled ratio moves by about +-0.07 between draws of
32 samples (the trained panorama network's 90% bootstrap interval), so the pooled 64 read the seam most precisely.

``--rows pass-grid`` adds the harmonisation pass's knobs that fit near 10x multidiffusion (U = 4, stride 2, from 0.7,
from 0.7 with U = 3) and the same network's seamless-by-construction reference: multidiffusion with feathered weights
at stride window / 4 (every position averaged over four windows from pure noise; incoherent, but it says what seam
ratio the model itself reaches when no window continues another). The seam ratio is read at the plan's gaps
(stride 8 latent px / 2 latent frames) for every row, whatever stride the row itself ran.

``--set field=value ...`` runs the default row with those config fields changed (instead of the default and the
previous default), e.g. ``--set harmonize_from=0.7``; an unknown field or value is refused.

``--rows inversion`` adds the curvature inversions the default was chosen against: 3 consecutive steps at the clean
end for the prunes and the final ranking (the default until stop 31), and 4 levels over 0.3 of the schedule for both
(the default's prunes, its final ranking made as deep).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, field_changes
from cdgs_gen.synthetic import (
    PanoramaWorld,
    VideoWorld,
    boundary_energy,
    check_every_offset,
    load_demo_panorama,
    load_demo_video,
    nll_threshold,
    window_gaps,
)

SPEC = {
    "panorama": dict(window=16, stride=8, axis=2, steps=50, size=dict(height=64, width=1024), length=128),
    "video": dict(window=4, stride=2, axis=0, steps=30, size=dict(num_frames=97, max_sequence_length=32), length=25),
}
PROMPT = {"panorama": "a wide landscape panorama", "video": "a subject moving"}
CONFIGS = {
    "default": (CDGSConfig.panorama(), {}),
    "previous default (harmonize_from=1)": (CDGSConfig.panorama(harmonize_from=1.0), {}),
}
PASS_GRID = {
    "pass U = 4": (CDGSConfig.panorama(harmonize_resample=4), {}),
    "pass at stride 2": (CDGSConfig.panorama(harmonize_stride=2), {}),
    "pass from 0.7": (CDGSConfig.panorama(harmonize_from=0.7), {}),
    "pass from 0.7, U = 3": (CDGSConfig.panorama(harmonize_from=0.7, harmonize_resample=3), {}),
    # the model's own seamless reference: no window continues another, each position averaged over four windows
    "multidiffusion, feathered, stride window/4": (
        CDGSConfig(method="multidiffusion", num_candidates=1, blend="feathered"),
        {"stride": "quarter"},
    ),
}

INVERSION_ROWS = {
    "3-step inversion (stop 31)": (CDGSConfig.panorama(inversion_steps=3, inversion_depth=None), {}),
    "prunes and ranking over 0.3": (CDGSConfig.panorama(final_inversion_depth=0.3), {}),
}


def sample_energies(latents: torch.Tensor, axis: int, stride: int) -> list[tuple[float, float]]:
    """Each sample's (difference energy at the plan's gaps, elsewhere)."""
    return [tuple(map(float, boundary_energy(z, axis, window_gaps(z.shape[axis], stride)))) for z in latents]


def pooled_ratio(energies: list[tuple[float, float]]) -> float:
    return sum(a for a, _ in energies) / sum(e for _, e in energies)


def energy_statistics(energies: list[tuple[float, float]]) -> tuple[float, float]:
    """The pooled ratio and the per-sample median of samples' (at the gaps, elsewhere) energies."""
    return pooled_ratio(energies), float(np.median([a / e for a, e in energies]))


def seam_statistics(latents: torch.Tensor, axis: int, stride: int) -> tuple[float, float]:
    return energy_statistics(sample_energies(latents, axis, stride))


def main(argv=None) -> dict:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--seeds", type=int, default=32)
    parser.add_argument("--kinds", nargs="+", default=list(SPEC), choices=list(SPEC))
    parser.add_argument("--models", nargs="+", default=["exact", "trained"], choices=["exact", "trained"])
    parser.add_argument("--rows", nargs="+", default=["default"], choices=["default", "pass-grid", "inversion"])
    parser.add_argument("--seed-sets", type=int, default=2, choices=[1, 2])
    parser.add_argument("--first-seed-set", type=int, default=0, choices=[0, 1], help="1: start at the second set")
    parser.add_argument(
        "--set", dest="sets", nargs="*", default=[], metavar="FIELD=VALUE", help="the default row's fields, changed"
    )
    args = parser.parse_args(argv)
    if args.seeds < 4:
        parser.error(f"--seeds must be >= 4, got {args.seeds}")
    try:
        changes = field_changes(args.sets)
        changed = {"default, " + " ".join(args.sets): (CDGSConfig.panorama(**changes), {})}  # named by the change
        default_rows = changed if changes else CONFIGS
    except (TypeError, ValueError) as error:
        parser.error(str(error))
    rows = {}
    print("| world | model | method | seed set | seam (pooled) | seam (median) | every offset | NFE x MD | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in args.kinds:
        spec = SPEC[kind]
        world = (PanoramaWorld() if kind == "panorama" else VideoWorld()).smooth()
        threshold = nll_threshold(world, spec["window"])
        gen = torch.Generator().manual_seed(11)
        per_style = max(1, args.seeds // len(world.style_names()))
        lone = torch.cat([world.sample(s, spec["length"], per_style, gen) for s in world.style_names()])
        pooled, median = seam_statistics(lone, spec["axis"], spec["stride"])
        print(f"| {kind} | world's own samples | - | - | {pooled:.3f} | {median:.3f} | - | - | - |")
        for model in args.models:
            load = load_demo_panorama if kind == "panorama" else load_demo_video
            pipe = load(world="smooth", trained=model == "trained")
            pipe.set_progress_bar_config(disable=True)
            md_nfe = None
            rows_to_run = {"multidiffusion": (CDGSConfig(method="multidiffusion", num_candidates=1), {})}
            if "default" in args.rows:
                rows_to_run.update(default_rows)
            if "pass-grid" in args.rows:
                rows_to_run.update(PASS_GRID)
            if "inversion" in args.rows:
                rows_to_run.update(INVERSION_ROWS)
            for name, (config, extra) in rows_to_run.items():
                extra = {k: spec["window"] // 4 if v == "quarter" else v for k, v in extra.items()}
                sets = (0, 500_000)[args.first_seed_set : args.first_seed_set + args.seed_sets]
                both: list[tuple[float, float]] = []  # every seed of every set, for the pooled row below
                for seed_set in (0,) if name == "multidiffusion" else sets:
                    b = config.population
                    gens = [
                        torch.Generator().manual_seed(seed_set + 1000 * s + k)
                        for s in range(args.seeds)
                        for k in range(b)
                    ]
                    start = time.perf_counter()
                    out = pipe(
                        [PROMPT[kind]] * args.seeds,
                        num_inference_steps=spec["steps"],
                        guidance_scale=1.0,
                        output_type="latent",
                        generator=gens,
                        search=config,
                        **spec["size"],
                        **extra,
                    )
                    seconds = time.perf_counter() - start
                    latents = (out.images if kind == "panorama" else out.frames).double()
                    nfe = sum(out.window_evaluations.values()) / args.seeds
                    md_nfe = md_nfe or nfe
                    if name == "multidiffusion":
                        continue  # the cost reference only
                    energies = sample_energies(latents, spec["axis"], spec["stride"])
                    both += energies
                    pooled, median = energy_statistics(energies)
                    every = np.mean(
                        [
                            check_every_offset(world, z, spec["axis"], spec["window"], threshold).coherent
                            for z in latents
                        ]
                    )
                    rows[(kind, model, name, seed_set)] = dict(pooled=pooled, median=median, every_offset=every)
                    print(
                        f"| {kind} | {model} | {name} | {seed_set} | {pooled:.3f} | {median:.3f} | {every:.2f} | "
                        f"{nfe / md_nfe:.1f} | {seconds:.0f} |",
                        flush=True,
                    )
                if name != "multidiffusion" and len(sets) > 1:
                    # a pooled ratio over 32 samples moves by about +-0.07 between draws (its 90% bootstrap interval
                    # on the trained panorama network, stop 53), so both sets pooled read the seam most precisely
                    label = "+".join(map(str, sets))
                    pooled = pooled_ratio(both)
                    rows[(kind, model, name, label)] = dict(pooled=pooled)
                    print(f"| {kind} | {model} | {name} | {label} (all {len(both)}) | {pooled:.3f} | - | - | - | - |")
    return rows


if __name__ == "__main__":
    main()
