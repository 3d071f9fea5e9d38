"""The new methods and options through the real pipelines on the bundled demo models (exact-score synthetic worlds),
judged by the worlds' own checker. Fixed seeds: each comparison is deterministic on CPU."""

import numpy as np
import pytest
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.synthetic import PanoramaWorld, VideoWorld, check_coherence, load_demo_panorama, load_demo_video
from cdgs_gen.synthetic import nll_threshold as _threshold


@pytest.fixture(scope="module")
def panorama():
    pipe = load_demo_panorama()
    pipe.set_progress_bar_config(disable=True)
    world = PanoramaWorld()
    return pipe, world, _threshold(world, 16) + 0.5


@pytest.fixture(scope="module")
def video():
    pipe = load_demo_video()
    pipe.set_progress_bar_config(disable=True)
    world = VideoWorld()
    return pipe, world, _threshold(world, 4) + 0.5


def _panoramas(panorama, config, seeds=4, width=1024, steps=30):
    pipe, world, threshold = panorama
    b = config.population
    gens = [torch.Generator().manual_seed(1000 * s + k) for s in range(seeds) for k in range(b)]
    out = pipe(
        ["a wide landscape panorama"] * seeds,
        height=64,
        width=width,
        num_inference_steps=steps,
        guidance_scale=1.0,
        output_type="latent",
        generator=gens,
        search=config,
    )
    reports = [check_coherence(world, z.double(), 2, 16, 8, threshold) for z in out.images]
    return reports, out


def test_default_cdgs_is_coherent_at_twice_the_length_where_multidiffusion_is_not(panorama):
    md, _ = _panoramas(panorama, CDGSConfig(method="multidiffusion", num_candidates=1))
    cdgs, out = _panoramas(panorama, CDGSConfig.panorama())
    assert sum(r.coherent for r in md) == 0 and np.mean([r.switches for r in md]) >= 2
    assert all(r.coherent for r in cdgs)
    md_nfe = 30 * 15  # T x windows of 1024 px at stride 64 px
    assert sum(out.window_evaluations.values()) / 4 < 10 * md_nfe  # the harmonisation pass included


def test_pruning_after_each_window_beats_plain_sequential_at_one_resample(panorama):
    plain, _ = _panoramas(panorama, CDGSConfig(method="sequential", num_candidates=1), seeds=8, steps=15)
    searched, _ = _panoramas(panorama, CDGSConfig.panorama(), seeds=8, steps=15)
    assert sum(r.coherent for r in searched) == 8 > sum(r.coherent for r in plain)


def test_window_selection_leaves_fewer_switches_than_candidate_selection(panorama):
    common = dict(
        method="cdgs",
        composition="overlap",
        num_candidates=8,
        max_resample=1,
        prune_score="disagreement",
        exploration_end=0.0,
    )
    whole, _ = _panoramas(panorama, CDGSConfig(**common, selection="candidate"), steps=20)
    spliced, _ = _panoramas(panorama, CDGSConfig(**common, selection="window"), steps=20)
    assert np.mean([r.switches for r in spliced]) < 0.5 * np.mean([r.switches for r in whole])


def test_free_disagreement_score_costs_no_model_call(panorama):
    config = CDGSConfig(method="cdgs", composition="overlap", num_candidates=4, max_resample=1)
    _, free = _panoramas(panorama, config.replace(prune_score="disagreement"), seeds=1)
    _, inverted = _panoramas(panorama, config.replace(prune_score="curvature"), seeds=1)
    assert "prune" not in free.window_evaluations
    assert inverted.window_evaluations["prune"] > 0
    assert free.window_evaluations["sample"] == inverted.window_evaluations["sample"]


def test_spotdiffusion_pipeline_uses_fewer_window_evaluations(panorama):
    _, md = _panoramas(panorama, CDGSConfig(method="multidiffusion", num_candidates=1), seeds=1)
    _, spot = _panoramas(panorama, CDGSConfig(method="spotdiffusion", num_candidates=1), seeds=1)
    assert sum(spot.window_evaluations.values()) < 0.7 * sum(md.window_evaluations.values())


def test_default_video_cdgs_keeps_one_subject_over_three_clips(video):
    pipe, world, threshold = video
    b = CDGSConfig.video().population
    gens = [torch.Generator().manual_seed(1000 * s + k) for s in range(3) for k in range(b)]
    out = pipe(
        ["a subject moving"] * 3,
        num_frames=145,
        num_inference_steps=12,
        guidance_scale=1.0,
        max_sequence_length=32,
        output_type="latent",
        generator=gens,
    )
    reports = [check_coherence(world, z.double(), 0, 4, 2, threshold) for z in out.frames]
    assert all(r.coherent for r in reports)


def test_search_argument_must_be_a_config(panorama):
    pipe = panorama[0]
    with pytest.raises(ValueError, match="search"):
        pipe("a panorama", height=64, width=256, search={"method": "cdgs"})
