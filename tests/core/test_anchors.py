"""Anchors and their blend (``Anchors.blended``): which anchored positions are released, at which level, and what a
composition returns there, checked against a closed-form model whose every sample is known."""

import pytest
import torch
from diffusers import DDIMScheduler
from helpers import gaussian_denoiser, make_scheduler

from cdgs_gen import (
    Anchors,
    CDGSConfig,
    ResamplingScheduler,
    SearchHooks,
    WindowCompositor,
    guided_search,
    plan_windows,
)


def _anchors(mask: list[int], value: float = -0.5) -> Anchors:
    m = torch.tensor(mask, dtype=torch.bool)[None]
    return Anchors(mask=m, values=torch.full(m.shape, value, dtype=torch.float64))


def test_the_blend_ramps_from_the_border_inwards_and_leaves_the_core_exact():
    blended = _anchors([0, 0, 1, 1, 1, 1, 1, 0]).blended(2, dims=(-1,))
    # depth 1 (next to generated content) is held for 1/3 of the levels, depth 2 for 2/3, depth 3 throughout
    expected = torch.tensor([[1, 1, 1 / 3, 2 / 3, 1, 2 / 3, 1 / 3, 1]], dtype=torch.float64)
    assert torch.allclose(blended.release, expected)
    assert blended.exact.tolist() == [[False, False, False, False, True, False, False, False]]
    # the edge of the array is no generated content; a wrapping dim is
    edge = _anchors([1, 1, 1, 0, 0, 0])
    assert edge.blended(1, dims=(-1,)).exact.tolist() == [[True, True, False, False, False, False]]
    assert edge.blended(1, dims=(-1,), circular=(-1,)).exact.tolist() == [[False, True, False, False, False, False]]
    assert edge.blended(0, dims=(-1,)) is edge


def test_a_blended_position_is_held_for_its_share_of_the_levels_from_the_composition_start():
    blended = _anchors([0, 1, 1, 1]).blended(1, dims=(-1,))  # position 1: release 1/2
    # a pass over levels 40..50 holds it at 40..44 and generates it from 45; a full run of 10 holds 0..4
    assert [bool(blended.held_at(level, 40, 50)[0, 1]) for level in (44, 45)] == [True, False]
    assert [bool(blended.held_at(level, 0, 10)[0, 1]) for level in (4, 5)] == [True, False]
    assert bool(blended.held_at(49, 40, 50)[0, 2]) and bool(blended.held_at(49, 40, 50)[0, 3])
    sample = torch.zeros(1, 4, dtype=torch.float64)
    assert blended.hold(sample).tolist() == [[0, 0, -0.5, -0.5]]  # the returned sample: exact positions only
    assert blended.place(sample).tolist() == [[0, -0.5, -0.5, -0.5]]  # what the sequence builds on: all


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_a_bad_width_is_refused(bad):
    with pytest.raises(ValueError, match="`width` must be an int >= 0"):
        _anchors([1, 0]).blended(bad, dims=(-1,))
    with pytest.raises(ValueError, match="`circular`"):
        _anchors([1, 0]).blended(1, dims=(-1,), circular=(0,))


def _run(config: CDGSConfig, anchors: Anchors, quiet) -> torch.Tensor:
    scheduler = make_scheduler(DDIMScheduler, steps=20)
    # every window's data is N(0.5, 1e-4^2): whatever the model generates ends within a few 1e-4 of 0.5
    model = gaussian_denoiser(scheduler, 4, mean=0.5, std=1e-4)
    latents = torch.randn(config.population, 12, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    result = guided_search(
        model,
        latents,
        ResamplingScheduler(scheduler),
        WindowCompositor({1: plan_windows(12, 4, 2)}),
        config,
        generator=torch.Generator().manual_seed(1),
        anchors=anchors,
        hooks=SearchHooks(progress_bar=quiet),
    )
    return result.latents


@pytest.mark.parametrize(
    "config",
    [CDGSConfig(method="multidiffusion", num_candidates=1), CDGSConfig(num_candidates=2)],
    ids=["multidiffusion", "cdgs (sequence, then the pass)"],
)
def test_blended_positions_are_generated_and_the_rest_of_the_anchor_is_exact(config, quiet):
    anchors = _anchors([1] * 6 + [0] * 6)  # the anchor -0.5 is far from anything the model generates (0.5)
    held = _run(config, anchors, quiet)
    assert torch.equal(held[:, :6], torch.full_like(held[:, :6], -0.5))
    blended = _run(config, anchors.blended(2, dims=(-1,)), quiet)
    assert torch.equal(blended[:, :4], torch.full_like(blended[:, :4], -0.5))  # deeper than the blend: exact
    assert (blended[:, 4:] - 0.5).abs().max() < 1e-3  # the blend: generated, as every free position is


def test_a_blend_needs_a_composition_that_renders_it(quiet):
    anchors = _anchors([1] * 6 + [0] * 6).blended(1, dims=(-1,))
    with pytest.raises(ValueError, match="harmonize_from=1"):
        _run(CDGSConfig(method="sequential", num_candidates=1), anchors, quiet)
