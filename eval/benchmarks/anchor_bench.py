"""Anchored generation on the synthetic worlds (ground truth): is the rest generated in the anchor's style?

    python -m cdgs_gen.eval.benchmarks.anchor_bench [--seeds 20] [--out runs/anchor] [--quick]
        [--variants default smooth smooth-trained] [--settings left center right "both ends" "first clip"
        "first frame" "first and last clip" "both ends, long gap" "first and last clip, long gap"]
        [--methods cdgs multidiffusion sequential] [--anchors true|clamped]
        [--anchor-blend PX FRAMES] [--set field=value ...] [--steps N] [--first-seed 0]

Through the real pipelines and the demo models, with the multimodal prompt (it names no style, so only the anchor
can choose one), the defaults of each method, and the world's exact likelihood as the judge:

* ``one anchor``: a clean crop of one style (a true window of the world: one of its samples that the demo VAE
  decodes without clamping, decoded to pixels as a user's image would be) at the left edge, the centre or the right
  edge of a 64 x 512 panorama, or the first 13 frames (4 latent frames) of a 49-frame video, or its first frame
  alone (``image=``, image-to-video: one latent frame);
  success = every window in distribution and in the anchor's style. The styles cycle over the seeds.
* ``two anchors``: one-window crops of two different styles at both ends (panorama: left and right edge; video: the
  first 13 frames as ``video=`` and the last window of another subject's clip as four ``keyframes`` at frames
  36..48); success = at most one style switch, and every window in distribution except the ones that straddle it
  (a window that holds a transition mixes two styles, which no single-style window of this world does). Switches
  and the worst window's NLL are reported beside it. ``both ends, one style``: two windows of one style at the
  panorama's ends, a gap of 256 px between them; ``first and last clip, one subject``: the keyframes from another
  clip of the clip's own subject; success for both as for one anchor. ``both ends, long gap`` and ``first and last
  clip, long gap``: two styles with room between them, a 64 x 1024 panorama (768 px between the photos) and a
  97-frame video (the keyframes at frames 84..96): at 512 px / 49 frames the crops of one window across either
  border reach to within two columns of each other (the video's share a latent frame), so no output can have them
  all in one style's distribution unless the two styles meet in a cut there; with the long gap they can, and the
  transition lies between them.
* ``styles kept``: the share of seeds whose first and last windows are in the anchors' styles with no switch but the
  one between two styles, whether or not every window is in the world's distribution (a trained network's windows
  never are, so its ``success`` reads 0 while its styles can all be kept);
  beside it, ``through a blend``: between two styles the transition's windows may carry a third label where they
  are a blend out of the distribution (at most one window's width of them), which a blend of two colours named as
  the colour between them does (:func:`_styles_kept_through_blend`);
* the anchored region itself: the maximum latent difference to the encoded image (0 = exact), the PSNR of the
  decoded region against ``vae.decode(vae.encode(image))``, and the seam: the mean absolute jump between the pixel
  columns across the anchor's border against the mean jump between neighbouring columns elsewhere; and the length
  benchmark's seam measure at the anchor's border (decoded difference energy at that one gap over elsewhere, pooled
  over the seeds, :meth:`~cdgs_gen.eval.benchmarks.world_grid.Runner.seam`), beside the same measure on 100 sets of
  as many of the world's own samples at the same gap: their median (about 1) and their 95th percentile, the bound
  (:func:`anchor_seam`): panorama and video alike;
* ``border crops in distribution``: the share of seeds whose every crop of one window at stride 1 that straddles an
  anchor border is under the strict threshold (the length benchmark's every-offset check, on the border's crops),
  and ``anchor in distribution``, the anchored window itself under it.

``--variants`` runs the worlds the length benchmark runs: today's (``default``), the smooth worlds' exact models
(``smooth``) and the networks trained on the smooth worlds (``smooth-trained``), where a seam at the border is
costliest and a trained network's continuation least exact.

``--first-seed S`` runs seeds S .. S + seeds - 1 (a second seed set: the pooled seam moves between sets).
``--steps N`` samples every world on N steps instead of its own (50 panorama, 30 video), e.g. FLUX.1 schnell's 4,
where the pipelines run the few-step default (:mod:`cdgs_gen.few_steps`); the flow variants (``flow``,
``smooth-flow``, ``smooth-flow-trained``) are the worlds' flow-matching forms.

Methods: ``cdgs`` (the package default), ``multidiffusion`` and ``sequential``, one batched call per method and
setting. Writes results.json and results.md.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser, field_changes, seeded_generators
from cdgs_gen.eval.benchmarks.world_grid import VARIANTS, WORLDS, Runner
from cdgs_gen.few_steps import at_steps
from cdgs_gen.pipelines.panorama_body import vae_encode
from cdgs_gen.synthetic import check_coherence

# ``--set field=value``: the cdgs row's config fields changed for a run (e.g. ``inversion_steps=3``)
CDGS_CHANGES: dict = {}

METHODS = {
    "cdgs": lambda world: CDGSConfig.preset("panorama" if world == "panorama" else "video", **CDGS_CHANGES),
    "multidiffusion": lambda world: CDGSConfig(method="multidiffusion", num_candidates=1),
    "sequential": lambda world: CDGSConfig(method="sequential", num_candidates=1),
}


# The demo VAEs decode a latent by upsampling it and clamping to [-1, 1]; a world sample with a value beyond +-1 comes
# back from its pixels as another latent, which is no sample of the world (a saturated photo of a world that has
# none), and no continuation can put the crops through it in distribution. The anchors are therefore true windows:
# world samples drawn again (seed + 1_000_000 k) until no value is clamped. ``--anchors clamped`` keeps the first
# draw of every seed, as this benchmark did until stop 40.
TRUE_ANCHORS = True
FIRST_SEED = 0  # --first-seed: a second seed set reads how much a pooled figure moves between sets


def _true_window(world, style: str, window: int, seed: int) -> torch.Tensor:
    """The first of the world's samples of ``style`` from seed ``10_000 + seed + 1_000_000 k`` that the decode does
    not clamp (every latent value in [-1, 1]); the first draw when ``TRUE_ANCHORS`` is off."""
    for k in range(1000):
        z = world.sample(style, window, generator=torch.Generator().manual_seed(10_000 + seed + 1_000_000 * k))
        if not TRUE_ANCHORS or float(z.abs().max()) <= 1:
            return z
    raise RuntimeError(f"no unclamped {style!r} window in 1000 draws")


def _panorama_crop(pipe, world, style: str, seed: int) -> torch.Tensor:
    """A one-window scene of ``style`` as pixels `(3, 64, 128)` in [0, 1]."""
    z = _true_window(world, style, WORLDS["panorama"]["window"], seed)
    return ((pipe.vae.decode(z.float()).sample[0] + 1) / 2).clamp(0, 1)


def _video_clip(pipe, world, subject: str, seed: int) -> torch.Tensor:
    """The first window of a clip of ``subject`` as pixel frames `(13, 3, 64, 64)` in [0, 1]."""
    z = _true_window(world, subject, WORLDS["video"]["window"], seed)
    video = pipe.vae.decode(z.float().permute(0, 2, 1, 3, 4)).sample[0].permute(1, 0, 2, 3)
    return ((video + 1) / 2).clamp(0, 1)


def straddling_in_distribution(world, latent: torch.Tensor, axis: int, borders: list[int], strict: float) -> bool:
    """Whether every crop of one window at stride 1 along ``axis`` that holds positions on both sides of an anchor
    border (``borders``: latent positions where an anchored span starts or ends) is under the world's strict
    threshold: the every-offset check of the length benchmark, on the crops the border is in."""
    window = WORLDS["panorama" if axis == 2 else "video"]["window"]
    length = latent.shape[axis]
    offsets = sorted({o for b in borders for o in range(max(0, b - window + 1), min(length - window, b - 1) + 1)})
    crops = torch.stack([latent.narrow(axis, o, window) for o in offsets])
    return bool((world.window_nll(crops, window).min(1).values <= strict).all())


def _reach(window: int, stride: int) -> int:
    """Windows of the plan within one window's width: ceil(window / stride)."""
    return -(-window // stride)


def _one_transition(report, window: int, stride: int) -> bool:
    """At most one style switch, and the out-of-distribution windows all straddle it (within window / stride)."""
    bad = [k for k, ood in enumerate(report.out_of_distribution) if ood]
    if report.switches > 1:
        return False
    if report.switches == 0:
        return not bad
    switch = next(k for k, (a, b) in enumerate(zip(report.styles, report.styles[1:])) if a != b)
    reach = _reach(window, stride)
    return all(switch - reach < k <= switch + reach for k in bad)


def _styles_kept(report, first: str, last: str) -> bool:
    """The anchors' styles kept, whether or not every window is in the world's distribution (a trained network's
    never are): the first window in ``first``'s style, the last in ``last``'s, and no switch beyond the one between
    them (none when they are one style)."""
    return report.styles[0] == first and report.styles[-1] == last and report.switches <= int(first != last)


def _styles_kept_through_blend(report, first: str, last: str, reach: int) -> bool:
    """As :func:`_styles_kept`, but between two styles the windows the transition passes through may carry another
    label when they are a blend: at most ``reach`` (window / stride: one window's width) of them, consecutive,
    between the last window of ``first``'s style and the first of ``last``'s, and each out of the world's
    distribution (a window of a third style in distribution is a third style, not a blend). A blend of red and green
    reads as yellow; :func:`_styles_kept` counts that as a second switch."""
    if first == last:
        return _styles_kept(report, first, last)
    labels = report.styles
    lead = next((k for k, st in enumerate(labels) if st != first), len(labels))
    tail = next((k for k, st in enumerate(reversed(labels)) if st != last), len(labels))
    middle = range(lead, len(labels) - tail)
    return (
        lead >= 1
        and tail >= 1
        and len(middle) <= reach
        and all(report.out_of_distribution[k] and labels[k] not in (first, last) for k in middle)
    )


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a - b) ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(1 / mse)


WORLD_SEAM_SETS = 100  # sets of the world's own samples behind each seam bound (see anchor_seam)


def anchor_seam(
    runner: Runner, name: str, variant: str, latents: list[torch.Tensor], gaps: list[int], sets: int | None = None
) -> dict:
    """The seam measure at the anchors' borders (latent positions ``gaps``) on the outputs, pooled over them, and the
    same measure on ``sets`` (default :data:`WORLD_SEAM_SETS`) sets of as many of the world's own samples of the same
    length at the same gaps: their median (``anchor_seam_world``, about 1) and their 95th percentile
    (``anchor_seam_bound``). A pooled ratio over 20 samples has heavy tails (one draw of 20 world samples at
    image-to-video's gap read 0.66, the median of 100 such draws 0.99, their 95th percentile 1.44), so an output is
    within the world's own samples' bound when its seam is at most the percentile that 20 of the world's own samples
    reach, not one draw of them."""
    pipe, world = runner.world(name, variant)[:2]
    stride = WORLDS[name]["stride"]
    length = latents[0].shape[-1] if name == "panorama" else latents[0].shape[0]
    gen = torch.Generator().manual_seed(3)
    styles = world.style_names()
    own = []
    for _ in range(WORLD_SEAM_SETS if sets is None else sets):
        samples = torch.cat([world.sample(styles[k % len(styles)], length, 1, gen) for k in range(len(latents))])
        own.append(runner.seam(name, pipe, samples.float(), stride, gaps=gaps))
    return {
        "anchor_seam": runner.seam(name, pipe, torch.stack(latents), stride, gaps=gaps),
        "anchor_seam_world": float(np.median(own)),
        "anchor_seam_bound": float(np.quantile(own, 0.95)),
    }


WORST_GAP_SETS = 20  # sets of the world's own samples behind the worst gap's bound


def worst_gap_seam(
    runner: Runner, name: str, variant: str, latents: list[torch.Tensor], anchored: list[int], sets: int | None = None
) -> dict:
    """The seam measure at each gap of the output on its own (a gap between two latent positions that are not both
    anchored), pooled over the seeds: the worst (``worst_gap_seam``) and where it is (``worst_gap``), beside the same
    worst over the same gaps on ``sets`` sets of as many of the world's own samples: their 95th percentile
    (``worst_gap_bound``). Where two styles meet the switch is somewhere: at an anchor's border that border's seam
    shows it, anywhere else only this does."""
    pipe, world = runner.world(name, variant)[:2]
    length = latents[0].shape[-1] if name == "panorama" else latents[0].shape[0]
    held = set(anchored)
    gaps = [[g] for g in range(1, length) if not (g - 1 in held and g in held)]
    profile = runner.seam_profile(name, pipe, torch.stack(latents), gaps)
    gen = torch.Generator().manual_seed(5)
    styles = world.style_names()
    own = []
    for _ in range(WORST_GAP_SETS if sets is None else sets):
        samples = torch.cat([world.sample(styles[k % len(styles)], length, 1, gen) for k in range(len(latents))])
        own.append(max(runner.seam_profile(name, pipe, samples.float(), gaps)))
    worst = int(np.argmax(profile))
    return {
        "worst_gap_seam": float(profile[worst]),
        "worst_gap": gaps[worst][0],
        "worst_gap_bound": float(np.quantile(own, 0.95)),
    }


def _panorama_span(position: str, length: int, window: int = 16) -> tuple[int, int]:
    """The latent columns (start, end) a one-window photo at ``position`` holds on a panorama ``length`` columns
    wide: (0, 16), (24, 40) and (48, 64) on 64 x 512."""
    start = {"left": 0, "center": (length - window) // 2, "right": length - window}[position]
    return start, start + window


def run_panorama(
    runner: Runner,
    method: str,
    seeds: int,
    two: bool,
    variant: str = "default",
    position: str = "left",
    same_style: bool = False,
    blend: int = 0,
    width: int = 512,
) -> dict:
    """One anchor at ``position`` (``two``: left and right, two styles; with ``same_style`` two windows of one style,
    so nothing between them has to change and the crops across both borders can all be in distribution) on a
    64 x ``width`` panorama (the right photo at its right end)."""
    pipe, world, threshold, strict = runner.world("panorama", variant)[:4]
    spec = WORLDS["panorama"]
    steps = runner.steps_of("panorama")
    styles = world.style_names()
    config = METHODS[method]("panorama")
    b = at_steps(config, steps).population  # the population the pipeline will run
    successes, switches, worst, exact, psnr, seam_ratio, latents = [], [], [], [], [], [], []
    straddling, anchor_in, kept, blend_kept = [], [], [], []
    reach = _reach(spec["window"], spec["stride"])
    positions = [position, "right"] if two else [position]
    length = width // 8
    spans = [_panorama_span(p, length) for p in positions]
    borders = [b for span in spans for b in span if 0 < b < length]  # latent columns where an anchored span ends
    start = time.perf_counter()
    nfe = 0.0
    for s in range(FIRST_SEED, FIRST_SEED + seeds):
        style = styles[s % len(styles)]
        images = [_panorama_crop(pipe, world, style, s)]
        if two:
            other = styles[(s + 1 + s // len(styles)) % len(styles)]
            if other == style:
                other = styles[(s + 1) % len(styles)]
            other = style if same_style else other
            images.append(_panorama_crop(pipe, world, other, s + 1000))
        generators = seeded_generators(s, b)
        out = pipe(
            spec["prompt"],
            height=64,
            width=width,
            num_inference_steps=steps,
            guidance_scale=1.0,
            output_type="latent",
            generator=generators,
            search=config,
            image=images,
            image_position=positions,
            anchor_blend=blend,
        )
        nfe += sum(out.window_evaluations.values())
        latent = out.images[0].double().cpu()
        latents.append(latent)
        report = check_coherence(world, latent, 2, spec["window"], spec["stride"], threshold)
        in_dist = not any(report.out_of_distribution)
        if two and not same_style:
            successes.append(_one_transition(report, spec["window"], spec["stride"]))
        else:
            successes.append(in_dist and all(st == style for st in report.styles))
        kept.append(_styles_kept(report, style, other if two else style))
        blend_kept.append(_styles_kept_through_blend(report, style, other if two else style, reach))
        switches.append(report.switches)
        worst.append(report.worst_nll)
        straddling.append(straddling_in_distribution(world, latent, 2, borders, strict))
        first = latent[..., spans[0][0] : spans[0][1]]
        anchor_in.append(bool(world.window_nll(first[None], spec["window"]).min() <= strict))
        encoded = vae_encode(pipe.vae, images[0][None] * 2 - 1)[0].double()
        exact.append(float((first - encoded).abs().max()))
        decoded = ((pipe.vae.decode(out.images[:1].float()).sample[0] + 1) / 2).clamp(0, 1)
        round_trip = ((pipe.vae.decode(encoded[None].float()).sample[0] + 1) / 2).clamp(0, 1)
        psnr.append(_psnr(decoded[:, :, spans[0][0] * 8 : spans[0][1] * 8], round_trip))
        jumps = (decoded[:, :, 1:] - decoded[:, :, :-1]).abs().mean(dim=(0, 1))  # (W - 1,) column jumps
        edge = (spans[0][1] if spans[0][1] < length else spans[0][0]) * 8  # px of the first anchor's border
        border = float(jumps[edge - 1])
        elsewhere = float(torch.cat([jumps[: edge - 1], jumps[edge:]]).mean())
        seam_ratio.append(border / max(elsewhere, 1e-12))
    return {
        "success": float(np.mean(successes)),
        "styles_kept": float(np.mean(kept)),
        "styles_kept_through_blend": float(np.mean(blend_kept)),
        "switches": float(np.mean(switches)),
        "worst_nll": float(np.mean(worst)),
        "anchor_max_latent_error": float(np.max(exact)),
        "anchor_psnr_db": float(np.mean(psnr)),
        "seam_jump_ratio": float(np.mean(seam_ratio)),
        "straddling_in_distribution": float(np.mean(straddling)),
        "anchor_in_distribution": float(np.mean(anchor_in)),
        **anchor_seam(runner, "panorama", variant, latents, borders),
        **worst_gap_seam(runner, "panorama", variant, latents, [c for a, b in spans for c in range(a, b)]),
        "nfe": nfe / seeds,
        "seconds": (time.perf_counter() - start) / seeds,
        "seeds": seeds,
    }


def run_video(
    runner: Runner,
    method: str,
    seeds: int,
    two: bool = False,
    variant: str = "default",
    blend: int = 0,
    image_start: bool = False,
    same_subject: bool = False,
    num_frames: int = 49,
) -> dict:
    """The first 13 frames held as ``video=`` (``image_start``: only the first frame, as ``image=``, image-to-video;
    ``two``: and the last window of another subject's clip as keyframes; with ``same_subject`` the last window of
    another clip of the same subject, so nothing between them has to change)."""
    pipe, world, threshold, strict = runner.world("video", variant)[:4]
    spec = WORLDS["video"]
    steps = runner.steps_of("video")
    subjects = world.style_names()
    config = METHODS[method]("video")
    b = at_steps(config, steps).population
    successes, switches, worst, exact, latents = [], [], [], [], []
    straddling, anchor_in, kept, blend_kept = [], [], [], []
    reach = _reach(spec["window"], spec["stride"])
    held = 1 if image_start else spec["window"]  # latent frames the start fixes: one image, or the clip's 4
    last = (num_frames - 1) // 4  # the last latent frame (the causal VAE: frame 4k is latent k)
    keyframes_from = last - 3  # keyframes at the last four latents (9..12 of 49 frames)
    borders = [held, keyframes_from] if two else [held]
    start = time.perf_counter()
    nfe = 0.0
    for s in range(FIRST_SEED, FIRST_SEED + seeds):
        subject = subjects[s % len(subjects)]
        clip = _video_clip(pipe, world, subject, s)
        keyframes = None
        last_subject = subject if same_subject or not two else subjects[(s + 1) % len(subjects)]
        if two:
            other = _video_clip(pipe, world, last_subject, s + 1000)
            keyframes = {4 * (keyframes_from + j): other[4 * j] for j in range(4)}  # the other clip's latents
        generators = seeded_generators(s, b)
        out = pipe(
            spec["prompt"],
            num_frames=num_frames,
            num_inference_steps=steps,
            guidance_scale=1.0,
            output_type="latent",
            generator=generators,
            search=config,
            video=None if image_start else clip,
            image=clip[0] if image_start else None,
            keyframes=keyframes,
            max_sequence_length=32,
            anchor_blend=blend,
        )
        nfe += sum(out.window_evaluations.values())
        latent = out.frames[0].double().cpu()
        latents.append(latent)
        report = check_coherence(world, latent, 0, spec["window"], spec["stride"], threshold)
        if two and not same_subject:
            successes.append(_one_transition(report, spec["window"], spec["stride"]))
        else:
            successes.append(not any(report.out_of_distribution) and all(st == subject for st in report.styles))
        kept.append(_styles_kept(report, subject, last_subject))
        blend_kept.append(_styles_kept_through_blend(report, subject, last_subject, reach))
        switches.append(report.switches)
        worst.append(report.worst_nll)
        straddling.append(straddling_in_distribution(world, latent, 0, borders, strict))
        anchor_in.append(bool(world.window_nll(latent[None, : spec["window"]], spec["window"]).min() <= strict))
        encoded = pipe.vae.encode((clip * 2 - 1).permute(1, 0, 2, 3)[None]).latent_dist.mode()[0].permute(1, 0, 2, 3)
        encoded = encoded[:held]  # the causal VAE: the first frame alone is latent 0
        exact.append(float((latent[:held] - encoded.double()).abs().max()))
    anchored = [*range(held), *(range(keyframes_from, last + 1) if two else ())]  # latent frames the user gave
    return {
        "success": float(np.mean(successes)),
        "styles_kept": float(np.mean(kept)),
        "styles_kept_through_blend": float(np.mean(blend_kept)),
        "switches": float(np.mean(switches)),
        "worst_nll": float(np.mean(worst)),
        "anchor_max_latent_error": float(np.max(exact)),
        "straddling_in_distribution": float(np.mean(straddling)),
        "anchor_in_distribution": float(np.mean(anchor_in)),
        **anchor_seam(runner, "video", variant, latents, borders),
        **worst_gap_seam(runner, "video", variant, latents, anchored),
        "nfe": nfe / seeds,
        "seconds": (time.perf_counter() - start) / seeds,
        "seeds": seeds,
    }


SETTINGS = (
    "left",
    "center",
    "right",
    "both ends",
    "both ends, one style",
    "both ends, long gap",
    "first clip",
    "first frame",
    "first and last clip",
    "first and last clip, one subject",
    "first and last clip, long gap",
)


def main(argv: list[str] | None = None) -> int:
    global TRUE_ANCHORS, FIRST_SEED
    parser = benchmark_parser(__doc__)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path("runs/anchor"))
    parser.add_argument("--quick", action="store_true", help="4 seeds, for a smoke run")
    parser.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. first-seed + seeds - 1")
    parser.add_argument("--steps", type=int, help="sample every world on this many steps (default: each its own)")
    parser.add_argument("--variants", nargs="+", default=["default"], choices=list(VARIANTS))
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=SETTINGS)
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument(
        "--anchors", default="true", choices=["true", "clamped"], help="true windows (default) or first draws"
    )
    parser.add_argument(
        "--anchor-blend",
        type=int,
        nargs=2,
        default=[0, 0],
        metavar=("PX", "FRAMES"),
        help="the pipelines' anchor_blend: px for the panoramas, frames for the videos (0 0: anchors held exactly)",
    )
    parser.add_argument(
        "--set", dest="sets", nargs="*", default=[], metavar="FIELD=VALUE", help="the cdgs row's fields"
    )
    args = parser.parse_args(argv)
    try:
        CDGS_CHANGES.clear()
        CDGS_CHANGES.update(field_changes(args.sets))
        CDGSConfig.preset("panorama", **CDGS_CHANGES)
    except (TypeError, ValueError) as error:
        parser.error(str(error))
    px, frames = args.anchor_blend
    TRUE_ANCHORS = args.anchors == "true"
    FIRST_SEED = args.first_seed
    seeds = 4 if args.quick else args.seeds
    runner = Runner(steps=args.steps)
    results: dict = {}
    for variant in args.variants:
        prefix = "" if variant == "default" else f"{variant} world, "
        settings = {
            "left": (
                "panorama: one anchor (left)",
                lambda m: run_panorama(runner, m, seeds, False, variant, "left", blend=px),
            ),
            "center": (
                "panorama: one anchor (center)",
                lambda m: run_panorama(runner, m, seeds, False, variant, "center", blend=px),
            ),
            "right": (
                "panorama: one anchor (right)",
                lambda m: run_panorama(runner, m, seeds, False, variant, "right", blend=px),
            ),
            "both ends": (
                "panorama: two anchors (both ends)",
                lambda m: run_panorama(runner, m, seeds, True, variant, "left", blend=px),
            ),
            "both ends, one style": (
                "panorama: two anchors of one style (both ends)",
                lambda m: run_panorama(runner, m, seeds, True, variant, "left", same_style=True, blend=px),
            ),
            "both ends, long gap": (
                "panorama: two anchors (both ends of 1024 px)",
                lambda m: run_panorama(runner, m, seeds, True, variant, "left", blend=px, width=1024),
            ),
            "first clip": ("video: first clip", lambda m: run_video(runner, m, seeds, variant=variant, blend=frames)),
            "first frame": (
                "video: image-to-video (the first frame)",
                lambda m: run_video(runner, m, seeds, variant=variant, image_start=True),
            ),
            "first and last clip": (
                "video: first clip and last clip",
                lambda m: run_video(runner, m, seeds, two=True, variant=variant),
            ),
            "first and last clip, one subject": (
                "video: first clip and last clip of one subject",
                lambda m: run_video(runner, m, seeds, two=True, variant=variant, same_subject=True),
            ),
            "first and last clip, long gap": (
                "video: first clip and last clip of 97 frames",
                lambda m: run_video(runner, m, seeds, two=True, variant=variant, num_frames=97),
            ),
        }
        for key in args.settings:
            setting, run = settings[key]
            results[prefix + setting] = {method: run(method) for method in args.methods}
            print(prefix + setting, "done", flush=True)
    given = argv if argv is not None else sys.argv[1:]
    command = ("python -m cdgs_gen.eval.benchmarks.anchor_bench " + " ".join(given)).strip()
    lines = [f"Command: `{command}`", ""]
    for setting, rows in results.items():
        first = next(iter(rows.values()))
        lines += [
            f"### {setting}",
            "",
            f"The world's own samples' seam at the same gap, {first['seeds']} samples: median"
            f" {first['anchor_seam_world']:.2f} and 95th percentile {first['anchor_seam_bound']:.2f} (the bound)"
            f" over {WORLD_SEAM_SETS} sets.",
            "",
            "| method | success | styles kept (through a blend) | switches | worst NLL | border crops in distribution "
            "| anchor in distribution | anchor max latent error | anchor PSNR (dB) | seam jump ratio "
            "| seam at the border | worst gap's seam (bound) at | NFE | s / sample |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for method, r in rows.items():
            psnr = f"{r['anchor_psnr_db']:.1f}" if "anchor_psnr_db" in r else "-"
            seam = f"{r['seam_jump_ratio']:.2f}" if "seam_jump_ratio" in r else "-"
            lines.append(
                f"| {method} | {r['success']:.2f} | {r['styles_kept']:.2f} ({r['styles_kept_through_blend']:.2f}) | "
                f"{r['switches']:.2f} | "
                f"{r['worst_nll']:.2f} | "
                f"{r['straddling_in_distribution']:.2f} | {r['anchor_in_distribution']:.2f} | "
                f"{r['anchor_max_latent_error']:.1e} | {psnr} | {seam} | {r['anchor_seam']:.2f} | "
                f"{r['worst_gap_seam']:.2f} ({r['worst_gap_bound']:.2f}) at {r['worst_gap']} | {r['nfe']:.0f} | "
                f"{r['seconds']:.2f} |"
            )
        lines.append("")
    text = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=2))
    (args.out / "results.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
