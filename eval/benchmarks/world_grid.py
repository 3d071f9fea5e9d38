"""The synthetic worlds as the benchmarks measure them: each world's steps, window and stride, its variants
(``default``, ``smooth``, ``smooth-trained`` and the flow-matching forms), the :class:`Runner` that loads each demo
pipeline once and judges samples with the world's exact likelihood, and the world-grid driver (one cell per world
variant and length, saved after every cell) that ``length_bench``, ``ranking_bench`` and ``cost_bench`` share."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, seeded_generators
from cdgs_gen.eval.benchmarks.synthetic_bench import WORLDS as SYNTHETIC_WORLDS
from cdgs_gen.few_steps import at_steps
from cdgs_gen.synthetic import (
    PanoramaWorld,
    VideoWorld,
    boundary_energy,
    check_coherence,
    check_every_offset,
    load_demo_panorama,
    load_demo_video,
    nll_threshold,
    window_gaps,
)


def default_config(world: str, **overrides) -> CDGSConfig:
    return (CDGSConfig.panorama if world == "panorama" else CDGSConfig.video)(**overrides)


# World variants: today's worlds (shipped closed-form models), the smooth worlds' exact models, and networks trained
# on the smooth worlds (a UNet2DConditionModel / CogVideoXTransformer3DModel, cdgs_gen.synthetic.train_demo_models).
VARIANTS = ("default", "smooth", "smooth-trained", "flow", "smooth-flow", "smooth-flow-trained")
# run unless --variants names others; the flow forms (the same worlds' exact models answering as flow-matching models
# on FlowMatchEulerDiscreteScheduler, shift 3) are asked for by name
DEFAULT_VARIANTS = ("default", "smooth", "smooth-trained")

# The synthetic benchmark's worlds (steps, window, stride) on their multimodal prompt, and the composed axis of one
# sample for the checker.
CHECKER_AXIS = {"panorama": 2, "video": 0}
WORLDS = {
    name: {
        "prompt": spec["prompts"]["multimodal"],
        "steps": spec["steps"],
        "window": spec["window"],
        "stride": spec["stride"],
        "axis": CHECKER_AXIS[name],
    }
    for name, spec in SYNTHETIC_WORLDS.items()
}


def size_of(world: str, mult: int) -> dict:
    """Pipeline size arguments for ``mult`` times the default length."""
    return {"height": 64, "width": 512 * mult} if world == "panorama" else {"num_frames": 48 * mult + 1}


def length_label(world: str, mult: int) -> str:
    return f"64x{512 * mult}" if world == "panorama" else f"{48 * mult + 1} frames"


def single(method: str, **overrides) -> CDGSConfig:
    return CDGSConfig(method=method, num_candidates=1, max_resample=1, **overrides)


class Runner:
    """Loads each world's demo pipeline once and judges samples with the world's exact likelihood."""

    def __init__(self, margin: float = 0.5, lone: int = 64, steps: int | None = None):
        """``steps``: every world sampled (its lone windows included) on that many steps instead of its own."""
        self.cache: dict = {}
        self.margin = margin
        self.lone = lone
        self.steps = steps

    def steps_of(self, world_name: str) -> int:
        return self.steps or WORLDS[world_name]["steps"]

    def world(self, name: str, variant: str = "default"):
        """``(pipe, world, threshold, strict threshold, calibration)`` of one world variant."""
        key = (name, variant)
        if key not in self.cache:
            smooth, trained = variant.startswith("smooth"), variant.endswith("trained")
            schedule = "flow" if "flow" in variant else "diffusion"
            load = load_demo_panorama if name == "panorama" else load_demo_video
            pipe = load(world="smooth" if smooth else "default", trained=trained, schedule=schedule)
            pipe.set_progress_bar_config(disable=True)
            world = PanoramaWorld() if name == "panorama" else VideoWorld()
            world = world.smooth() if smooth else world
            quantile = nll_threshold(world, WORLDS[name]["window"])
            self.cache[key] = (pipe, world, quantile + self.margin, quantile, {})
            self.cache[key] = (*self.cache[key][:3], *self._calibrate(key, quantile))
        return self.cache[key]

    def _calibrate(self, key, quantile: float) -> tuple[float, dict]:
        """The strict threshold (the world's quantile, or the worst lone window of the same sampler if higher) and
        the reference seam ratio of the world's lone samples (decoded, pooled)."""
        name, variant = key
        pipe, world = self.cache[key][:2]
        spec = WORLDS[name]
        one = {"height": 64, "width": 8 * spec["window"]} if name == "panorama" else {"num_frames": 13}
        gens = [torch.Generator().manual_seed(7_000_000 + s) for s in range(self.lone)]
        kwargs = {"max_sequence_length": 32} if name == "video" else {}
        out = pipe(
            [spec["prompt"]] * self.lone,
            num_inference_steps=self.steps_of(name),
            guidance_scale=1.0,
            output_type="latent",
            generator=gens,
            search=single("multidiffusion"),
            **one,
            **kwargs,
        )
        lone = out.images if name == "panorama" else out.frames
        nll = world.window_nll(lone.double().cpu(), spec["window"]).min(dim=1).values
        strict = max(quantile, float(nll.max()))
        gen = torch.Generator().manual_seed(1)
        length = 4 * spec["window"]
        scenes = [world.sample(style, length, 8, gen) for style in world.style_names()]
        reference = self.seam(name, pipe, torch.cat(scenes).float(), spec["stride"])
        calibration = {
            "world_threshold": quantile,
            "strict_threshold": strict,
            "lone_in_distribution": float((nll <= quantile).double().mean()),
            "lone_worst_minus_quantile": float(nll.max()) - quantile,
            "lone_seam": reference,
        }
        return strict, calibration

    @staticmethod
    def seam(world_name: str, pipe, latents: torch.Tensor, stride: int, gaps: list[int] | None = None) -> float:
        """The seam ratio of decoded samples, pooled: difference energy at the plan's window boundaries (or at
        ``gaps``, latent positions: e.g. an anchor's border) over the energy elsewhere
        (:func:`~cdgs_gen.synthetic.boundary_energy`), each summed over the samples."""
        length = latents.shape[-1] if world_name == "panorama" else latents.shape[1]
        return Runner.seam_profile(world_name, pipe, latents, [gaps or window_gaps(length, stride)])[0]

    @staticmethod
    def seam_profile(world_name: str, pipe, latents: torch.Tensor, gap_sets: list[list[int]]) -> list[float]:
        """:meth:`seam` at each set of gaps in ``gap_sets``, every sample decoded once."""
        at, elsewhere = [0.0] * len(gap_sets), [0.0] * len(gap_sets)
        with torch.no_grad():
            for z in latents:
                if world_name == "panorama":  # (3, h, w) -> (3, 8h, 8w); a latent step spreads over 8 px
                    decoded, axis, band, offset = pipe.vae.decode(z[None].float()).sample[0], 2, 8, None
                else:  # (F, 3, h, w) -> (3, 1 + 4 (F - 1), 8h, 8w); latent k moves over frames 4k - 3 .. 4k
                    decoded = pipe.vae.decode(z.permute(1, 0, 2, 3)[None].float()).sample[0]
                    axis, band, offset = 1, 4, 4
                for k, gaps in enumerate(gap_sets):
                    a, e = boundary_energy(decoded, axis, gaps, band=band, offset=offset)
                    at[k], elsewhere[k] = at[k] + a, elsewhere[k] + e
        return [a / max(e, 1e-30) for a, e in zip(at, elsewhere)]

    def judge(self, world_name: str, variant: str, samples: torch.Tensor, stride: int | None = None) -> dict:
        """Both checkers and the decoded seam ratio of finished samples `(N, *S)` (latents) of one world variant."""
        pipe, world, threshold, strict, calibration = self.world(world_name, variant)
        spec = WORLDS[world_name]
        window_stride = stride or spec["stride"]
        reports = [
            check_coherence(world, s.double().cpu(), spec["axis"], spec["window"], window_stride, threshold)
            for s in samples
        ]
        offsets = [check_every_offset(world, s.double().cpu(), spec["axis"], spec["window"], strict) for s in samples]
        return {
            "coherence": float(np.mean([r.coherent for r in reports])),
            "switches": float(np.mean([r.switches for r in reports])),
            "worst_nll": float(np.mean([r.worst_nll for r in reports])),
            "one_style": float(np.mean([r.switches == 0 for r in offsets])),
            "every_offset": float(np.mean([r.coherent for r in offsets])),
            "worst_over_strict": float(np.median([r.worst_nll - strict for r in offsets])),
            "seam": self.seam(world_name, pipe, samples.cpu(), window_stride),
            "lone_seam": calibration["lone_seam"],
        }

    def run(
        self,
        world_name: str,
        mult: int,
        config: CDGSConfig,
        seeds: int,
        stride: int | None = None,
        seed0: int = 0,
        eta: float = 0.0,
        variant: str = "default",
    ) -> dict:
        """One batched pipeline call for all seeds; coherence (both checkers), seams, NFE and seconds per sample."""
        pipe = self.world(world_name, variant)[0]
        spec = WORLDS[world_name]
        b = at_steps(config, self.steps_of(world_name)).population  # the population the pipeline will run
        generators = seeded_generators(range(seed0, seed0 + seeds), b)
        kwargs = dict(
            num_inference_steps=self.steps_of(world_name),
            guidance_scale=1.0,
            output_type="latent",
            generator=generators,
            search=config,
            stride=stride,
            eta=eta,
            **size_of(world_name, mult),
        )
        if world_name == "video":
            kwargs["max_sequence_length"] = 32
        start = time.perf_counter()
        out = pipe([spec["prompt"]] * seeds, **kwargs)
        seconds = (time.perf_counter() - start) / seeds
        samples = out.images if world_name == "panorama" else out.frames
        return self.judge(world_name, variant, samples, stride) | {
            "nfe": sum(out.window_evaluations.values()) / seeds,
            "nfe_by_phase": {k: v / seeds for k, v in out.window_evaluations.items()},
            "seconds": seconds,
            "seeds": seeds,
            "eta": eta,
            "variant": variant,
            "config": config.as_dict(),
        }


def world_key(world: str, variant: str) -> str:
    return world if variant == "default" else f"{world}/{variant}"


def base_world(key: str) -> str:
    return key.split("/")[0]


def world_grid_parser(doc: str, out: str):
    """The parser of a script that runs one cell per world variant and length with the same seeds and checkers
    (``ranking_bench``, ``cost_bench``): ``--seeds --lengths --worlds --variants --lone --steps --out --summarize``."""
    parser = benchmark_parser(doc)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--lengths", type=int, nargs="+", default=[1, 2, 4], choices=[1, 2, 4])
    parser.add_argument("--worlds", nargs="+", default=list(WORLDS), choices=list(WORLDS))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--lone", type=int, default=64, help="lone windows that calibrate the strict threshold")
    parser.add_argument("--steps", type=int, help="sample every world on this many steps (default: each its own)")
    parser.add_argument("--out", type=Path, default=Path(out))
    parser.add_argument("--summarize", type=Path, nargs="+", help="one table from saved results.json (merged)")
    return parser


def merge_saved(paths) -> dict:
    """Saved ``results.json`` files as one: their rows merged, their commands joined (the last file's other keys)."""
    merged: dict = {}
    commands = []
    for path in paths:
        data = json.loads(Path(path).read_text())
        rows = {**merged.get("rows", {}), **data["rows"]}
        merged.update(data)
        merged["rows"] = rows
        commands.append(data["command"])
    merged["commands"] = commands
    merged["command"] = "`; `".join(commands)
    return merged


def run_world_grid(args, results: dict, cell, to_markdown) -> dict:
    """``cell(world, mult, variant)`` for every world variant and length of ``args`` into ``results["rows"]``, saved
    after every cell (``results.partial.json``), then written as results.json / results.md and printed."""
    args.out.mkdir(parents=True, exist_ok=True)
    results["rows"] = {}
    for variant in args.variants:
        for world in args.worlds:
            key = world_key(world, variant)
            results["rows"][key] = {}
            for mult in tqdm(args.lengths, desc=key):
                results["rows"][key][str(mult)] = cell(world, mult, variant)
                (args.out / "results.partial.json").write_text(json.dumps(results, indent=2))
    table = to_markdown(results)
    (args.out / "results.md").write_text(table)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    print(table)
    return results
