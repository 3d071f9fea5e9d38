"""The generations the parallel tests run on one process and on a group of 2 or 3 (``parallel_worker.py``): every
method of both demo pipelines, pruning on, with the schedulers whose state moves with the survivors."""

from __future__ import annotations

import time

import torch
from diffusers import DDIMScheduler, DPMSolverMultistepScheduler

from cdgs_gen import CDGSConfig

PANORAMA = dict(height=64, width=256, num_inference_steps=8, guidance_scale=1.0, output_type="latent")
VIDEO = dict(num_frames=29, num_inference_steps=8, guidance_scale=1.0, output_type="latent")

# name -> (pipeline kind, call arguments, scheduler class or None for the demo's own)
CASES: dict[str, tuple[str, dict, type | None]] = {
    # the default: sequential composition, the population pruned after every window
    "panorama-cdgs": ("panorama", dict(method="cdgs", num_candidates=4), None),
    # the short search: the population on 0.3 of the levels, the best one (or two, ranked again) harmonised
    "panorama-cdgs-short": (
        "panorama",
        dict(num_candidates=4, search=CDGSConfig.short_search(num_candidates=4)),
        None,
    ),
    "panorama-cdgs-short-top2": (
        "panorama",
        dict(num_candidates=4, search=CDGSConfig.short_search(num_candidates=4, harmonize_candidates=2)),
        None,
    ),
    # the paper's parallel search: candidates pruned by curvature, spliced windows, the free disagreement score
    "panorama-cdgs-overlap": (
        "panorama",
        dict(num_candidates=4, search=CDGSConfig.panorama(composition="overlap", num_candidates=4)),
        None,
    ),
    "panorama-cdgs-splice": (
        "panorama",
        dict(
            num_candidates=4, search=CDGSConfig.panorama(composition="overlap", selection="window", num_candidates=4)
        ),
        None,
    ),
    "panorama-cdgs-disagreement": (
        "panorama",
        dict(
            num_candidates=4,
            search=CDGSConfig.panorama(composition="overlap", prune_score="disagreement", num_candidates=4),
        ),
        None,
    ),
    # multistep history (DPM-Solver++) and the scheduler's own step noise (DDIM eta > 0) move with the survivors
    "panorama-cdgs-dpm": (
        "panorama",
        dict(num_candidates=4, search=CDGSConfig.panorama(composition="overlap", num_candidates=4)),
        DPMSolverMultistepScheduler,
    ),
    "panorama-cdgs-eta": (
        "panorama",
        dict(num_candidates=4, eta=0.5, search=CDGSConfig.panorama(composition="overlap", num_candidates=4)),
        DDIMScheduler,
    ),
    "panorama-resample": ("panorama", dict(method="resample", num_candidates=3), None),
    "panorama-multidiffusion": ("panorama", dict(method="multidiffusion", num_candidates=1), None),
    "panorama-best-of-3": ("panorama", dict(method="multidiffusion", num_candidates=3), None),
    "panorama-spotdiffusion": ("panorama", dict(method="spotdiffusion", num_candidates=3), None),
    "panorama-sequential": ("panorama", dict(method="sequential", num_candidates=3), None),
    "video-cdgs": ("video", dict(method="cdgs", num_candidates=4), None),
    "video-cdgs-overlap": (
        "video",
        dict(num_candidates=4, search=CDGSConfig.video(composition="overlap", num_candidates=4)),
        None,
    ),
    "video-multidiffusion": ("video", dict(method="multidiffusion", num_candidates=1), None),
    "video-sequential": ("video", dict(method="sequential", num_candidates=3), None),
}


# On three processes the window mode runs where it is the only mode, and on one search of each loop and pipeline
# (its row split does not depend on the method; each of its collectives costs a few ms on an oversubscribed CPU).
THREE_PROCESS_WINDOWS = {"panorama-cdgs", "video-cdgs-overlap"}


def modes_for(name: str, world_size: int) -> list[str]:
    """The parallel modes a case runs in on ``world_size`` processes (candidates needs a candidate each)."""
    if CASES[name][1]["num_candidates"] < world_size:
        return ["windows"]
    if world_size == 3 and name not in THREE_PROCESS_WINDOWS:
        return ["candidates"]
    return ["candidates", "windows"]


def run_case(pipes: dict, name: str, parallel=None, seed: int = 100, **extra) -> dict:
    """One case's result: the returned latents, scores and window evaluations."""
    kind, kwargs, scheduler_cls = CASES[name]
    pipe = pipes[kind]
    original = pipe.scheduler
    if scheduler_cls is not None:
        pipe.scheduler = scheduler_cls.from_config(original.config)
    try:
        common = PANORAMA if kind == "panorama" else VIDEO
        prompt = "a wide landscape at sunset" if kind == "panorama" else "a red subject"
        b = kwargs["num_candidates"]
        generators = [torch.Generator().manual_seed(seed + k) for k in range(b)]
        seen, start = pipe.rows_seen[0], time.perf_counter()
        out = pipe(prompt, generator=generators, parallel=parallel, **common, **kwargs, **extra)
    finally:
        pipe.scheduler = original
    latents = out.images if kind == "panorama" else out.frames
    return {
        "latents": latents,
        "scores": out.scores,
        "evaluations": dict(out.window_evaluations),
        "rows_here": pipe.rows_seen[0] - seen,  # the window rows this process's model evaluated
        "seconds": time.perf_counter() - start,
    }


def load_pipes() -> dict:
    """The demo pipelines, their denoisers counting the window rows they are asked for (``pipe.rows_seen``)."""
    from cdgs_gen.synthetic import load_demo_panorama, load_demo_video

    pipes = {"panorama": load_demo_panorama(), "video": load_demo_video()}
    for pipe in pipes.values():
        pipe.set_progress_bar_config(disable=True)
        model = getattr(pipe, "unet", None) or pipe.transformer
        predict = model.predict
        pipe.rows_seen = [0]

        def counting(x, timestep, states, predict=predict, seen=pipe.rows_seen):
            seen[0] += x.shape[0]
            return predict(x, timestep, states)

        model.predict = counting
    return pipes
