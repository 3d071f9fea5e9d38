"""The harmonisation pass rendering best first (``harmonize_tolerance``): the winner, and the next candidate only when
the pass made the winner's score jump (a decision the search made, flipped)."""

import math

import pytest
import torch
from diffusers import DDPMScheduler
from helpers import make_scheduler, model_levels
from tqdm import tqdm

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.cost import planned_cost
from cdgs_gen.population import score_candidates
from cdgs_gen.toy.chain import ToyChain

TRIALS, B = 12, 6
# the test suite's 6-long chain (tests/core/test_search.py), where the pass from 0.8 on DDPM's schedule breaks links
BASE = dict(method="cdgs", num_candidates=B, max_resample=4, pruning_end=1.0, inversion_steps=4)


def _chain(config: CDGSConfig, anchored: bool = True):
    chain = ToyChain(6)
    scheduler = make_scheduler(DDPMScheduler, steps=20)
    x = torch.randn(TRIALS * B, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    comp = WindowCompositor({1: plan_windows(6, 2, 1)})
    result = guided_search(
        chain.denoiser(*model_levels(scheduler)),
        x * ResamplingScheduler(scheduler).init_noise_scale,
        ResamplingScheduler(scheduler),
        comp,
        config,
        generator=torch.Generator().manual_seed(0),
        anchors=chain.anchors() if anchored else None,
        hooks=SearchHooks(progress_bar=lambda total: tqdm(total=total, disable=True)),
    )
    return result, chain, scheduler, comp


def test_best_first_rendering_restores_the_links_a_pass_broke_for_a_fraction_of_rendering_them_all():
    winner_only, chain, *_ = _chain(CDGSConfig(**BASE, harmonize_tolerance=math.inf))
    best_first, *_ = _chain(CDGSConfig(**BASE))
    every_one, *_ = _chain(CDGSConfig(**BASE, harmonize_tolerance=0.0))
    assert chain.success(winner_only.latents).float().mean() <= 0.85  # the pass broke links the search had made
    assert bool(chain.success(best_first.latents).all())
    assert bool(chain.success(every_one.latents).all())
    evals = [r.stats.window_evals for r in (winner_only, best_first, every_one)]
    assert evals[0] < evals[1] < evals[2]
    # one more render per broken chain, not B - 1 more per chain
    one_render = (evals[2] - evals[0]) / (TRIALS * (B - 1))
    assert evals[1] - evals[0] <= 0.5 * TRIALS * one_render


def test_the_returned_score_is_the_rendered_candidates_own_score_and_the_best_rendered():
    config = CDGSConfig(**BASE, harmonize_tolerance=0.0)  # every candidate rendered: the best of B comes back
    result, _, scheduler, comp = _chain(config)
    chain = ToyChain(6)
    again = score_candidates(
        chain.denoiser(*model_levels(scheduler)), result.latents, ResamplingScheduler(scheduler), comp, config
    )
    torch.testing.assert_close(result.scores[:, 0], again.double(), rtol=1e-6, atol=1e-9)
    assert result.population_index.shape == (TRIALS, 1)


def test_the_planned_price_brackets_what_a_best_first_run_spends():
    config = CDGSConfig(**BASE)
    result, _, scheduler, comp = _chain(config, anchored=False)  # the planned price knows no anchors
    planned = planned_cost(_timed(scheduler), comp, config, (6,))
    spent = result.stats.window_evals / TRIALS
    assert planned.total < spent < planned.at_most
    none_again, *_ = _chain(config.replace(harmonize_tolerance=math.inf), anchored=False)
    assert planned.total == none_again.stats.window_evals / TRIALS
    every_one, *_ = _chain(config.replace(harmonize_tolerance=0.0), anchored=False)
    assert planned.at_most == every_one.stats.window_evals / TRIALS
    assert f"up to {planned.at_most}" in planned.describe("cdgs")


def test_the_pass_starts_at_0_75_of_the_levels_and_at_0_8_in_a_call_with_anchors():
    """The default pass's start (stop 51): level round(0.75 T) of T, and 0.8's in a call with anchors (its windows
    on an anchor are guided, a second forward each; the anchored figures were measured at 0.8); a harmonize_from the
    caller sets is kept with or without anchors."""
    scheduler = make_scheduler(DDPMScheduler, steps=20)
    comp = WindowCompositor({1: plan_windows(6, 2, 1)})

    def sampled(config, anchors):  # the search's evaluations and the pass's (the search's are the same in all three)
        return planned_cost(_timed(scheduler), comp, config, (6,), anchors).by_phase["sample"]

    held = ToyChain(6).anchors()
    default, at_075, at_08 = (CDGSConfig(harmonize_from=h) for h in (None, 0.75, 0.8))
    assert default.harmonize_level(20) == at_075.harmonize_level(20) == 15 and at_08.harmonize_level(20) == 16
    assert sampled(default, None) == sampled(at_075, None) > sampled(at_08, None)
    assert sampled(default, held) == sampled(at_08, held) < sampled(at_075, held)


def _timed(scheduler):
    copy = scheduler.__class__.from_config(scheduler.config)
    copy.set_timesteps(scheduler.num_inference_steps)
    return copy


@pytest.mark.parametrize("value", [-1.0, "2", True, float("nan")])
def test_a_bad_tolerance_is_refused_naming_the_field(value):
    with pytest.raises(ValueError, match="harmonize_tolerance"):
        CDGSConfig(harmonize_tolerance=value)


def test_the_full_search_and_the_short_search_render_no_second_candidate():
    assert not CDGSConfig.full_search().renders_best_first
    assert not CDGSConfig.short_search().renders_best_first
    default = CDGSConfig()
    assert default.renders_best_first and default.rendered_candidates == default.population
    assert default.effective_search_fraction == 0.3
    assert CDGSConfig(harmonize_from=1.0).effective_search_fraction == 1.0  # no pass: every level
    assert CDGSConfig(method="sequential").effective_search_fraction == 1.0


def test_the_score_after_the_pass_leaves_out_the_windows_a_photo_holds_as_the_search_did():
    """The search skips a window held throughout by anchors, so its ranking has no score there; the score after
    the pass must leave it out too, or a photo that curves more than the rest would make the tolerance fire."""
    from cdgs_gen import Anchors
    from cdgs_gen.harmonization import _rendered_scores
    from cdgs_gen.population import Population, curvature, inversion_levels

    scheduler = ResamplingScheduler(make_scheduler(DDPMScheduler, steps=20))
    comp = WindowCompositor({1: plan_windows(6, 2, 2)})  # windows (0, 1), (2, 3), (4, 5)

    def predict(windows, t, rows):  # a nonlinear denoiser: large values curve its inversion most
        return torch.tanh(3 * windows) * windows

    x = torch.randn(3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    x[:, :2] = 4.0  # the photo: the most curved window
    mask = torch.zeros(1, 6, dtype=torch.bool)
    mask[:, :2] = True
    config = CDGSConfig()
    windows = comp.split(x)
    every = curvature(predict, windows, comp.rows(3), scheduler, comp, config, "prune").reshape(3, 3).double()
    assert bool((every[:, 0] > every[:, 1:].amax(dim=1)).all())
    comp.stats.by_phase.clear()
    picked = torch.arange(3)
    scores = _rendered_scores(predict, x, picked, scheduler, comp, config, Population(None, 3), Anchors(mask, x))
    assert torch.allclose(scores, every[:, 1:].amax(dim=1))
    levels = len(inversion_levels(scheduler, config, "prune"))
    assert comp.stats.by_phase["final"] == 3 * 2 * levels  # the two free windows of each row, at every level
    unanchored = _rendered_scores(predict, x, picked, scheduler, comp, config, Population(None, 3), None)
    assert torch.allclose(unanchored, every[:, 0])
