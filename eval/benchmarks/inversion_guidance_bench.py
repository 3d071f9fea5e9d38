"""Does the guidance scale of the curvature scores change what CDGS keeps? Measured on the synthetic video world.

    python -m cdgs_gen.eval.benchmarks.inversion_guidance_bench [--seeds 12] [--guidance 6] \
        [--out runs/inversion_guidance]

The video pipeline with CogVideoX's dynamic CFG (the sampling scale rises from 1 to 1 + g over the schedule) on the
styled prompt (``"a red subject moving"``: CFG sharpens the named subject; the negative prompt names none), the
package's default cdgs (sequential windows, B = 4, K = 2, a prune after every window, a final ranking), at 1x and 2x
the default length (49 / 97 frames), with the default inversion (4 levels over 0.3 of the schedule), the previous
default's 3 consecutive steps and the paper's P = T/2. One run per
``inversion_guidance_scale`` setting, same seeds:

* ``"sampling"``: the scores use the sampler's scale of the moment (what the pipelines did before the option);
* ``None`` (the default): the call's ``guidance_scale`` g for every score of the call;
* ``1.0``: no guidance in the scores (the conditional model alone).

Per setting: the checker's coherence rate and mean worst window NLL of the returned video, and the fraction of seeds
whose returned video differs from the ``"sampling"`` one (a changed ranking somewhere along the search), and the mean
final curvature score of the returned videos (which shows the scores themselves do move with the setting).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import seeded_generators
from cdgs_gen.eval.benchmarks.world_grid import WORLDS, Runner

SETTINGS = {"sampling": "sampling", "call's guidance_scale (default)": None, "1.0 (no guidance)": 1.0}
PROMPT = "a red subject moving"


# A 3-step inversion at the clean end (abar >= 0.73 on T = 30) sits where the demo model's conditional and
# unconditional predictions coincide; the default's 4 levels over 0.3 of the schedule and the paper's P = T/2 inversion
# reach levels where guidance matters.
INVERSIONS = {
    "4 levels over 0.3 (default)": {},
    "3 consecutive steps (before)": {"inversion_steps": 3, "inversion_depth": None},
    "P = T/2 (paper)": {"inversion_steps": None, "inversion_fraction": 0.5},
}


def run(runner: Runner, mult: int, seeds: int, guidance: float, setting, inversion: dict) -> tuple[torch.Tensor, dict]:
    pipe, world, threshold = runner.world("video")
    spec = WORLDS["video"]
    config = CDGSConfig.video(**inversion)
    b = config.population
    generators = seeded_generators(range(seeds), b)
    out = pipe(
        [PROMPT] * seeds,
        negative_prompt=[""] * seeds,
        num_frames=48 * mult + 1,
        num_inference_steps=spec["steps"],
        guidance_scale=guidance,
        use_dynamic_cfg=True,
        output_type="latent",
        generator=generators,
        search=config,
        max_sequence_length=32,
        inversion_guidance_scale=setting,
    )
    from cdgs_gen.synthetic import check_coherence

    reports = [
        check_coherence(world, s.double().cpu(), spec["axis"], spec["window"], spec["stride"], threshold)
        for s in out.frames
    ]
    stats = {
        "coherence": float(np.mean([r.coherent for r in reports])),
        "worst_nll": float(np.mean([r.worst_nll for r in reports])),
        "nfe": sum(out.window_evaluations.values()) / seeds,
        "mean_final_score": float(out.scores.double().mean()),
    }
    return out.frames, stats


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--guidance", type=float, default=6.0)
    parser.add_argument("--lengths", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--out", type=Path, default=Path("runs/inversion_guidance"))
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    runner = Runner()
    results = {}
    print(f"video world, prompt {PROMPT!r}, dynamic CFG g = {args.guidance}, default cdgs, {args.seeds} seeds")
    print(
        "| length | inversion | scores' guidance | coherence | worst NLL | differs from sampling | final score | NFE |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for mult in args.lengths:
        for inversion_label, inversion in INVERSIONS.items():
            reference = None
            for label, setting in SETTINGS.items():
                frames, stats = run(runner, mult, args.seeds, args.guidance, setting, inversion)
                if reference is None:
                    reference = frames
                differs = [not torch.equal(a, b) for a, b in zip(frames, reference)]
                stats["differs_from_sampling"] = float(np.mean(differs))
                results[f"{mult}x / {inversion_label} / {label}"] = stats
                print(
                    f"| {48 * mult + 1} frames | {inversion_label} | {label} | {stats['coherence']:.2f} | "
                    f"{stats['worst_nll']:.3f} | {stats['differs_from_sampling']:.2f} | "
                    f"{stats['mean_final_score']:.4g} | {stats['nfe']:.0f} |"
                )
    args.out.mkdir(parents=True, exist_ok=True)
    settings = {"seeds": args.seeds, "guidance": args.guidance, "prompt": PROMPT, "lengths": args.lengths}
    (args.out / "results.json").write_text(json.dumps({"settings": settings, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
