"""The short search schedule, the prunes' scores as the final ranking, and the planned price."""

import pytest
import torch
from diffusers import DDIMScheduler, FlowMatchEulerDiscreteScheduler
from helpers import gaussian_denoiser, make_scheduler, model_levels

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.cost import planned_cost
from cdgs_gen.short_schedule import ShortSchedule, short_levels
from cdgs_gen.toy import GaussianMixtureDenoiser


def test_short_levels_spread_evenly_from_the_noisiest():
    assert short_levels(50, 10) == list(range(0, 50, 5))
    assert short_levels(30, 6) == list(range(0, 30, 5))
    assert short_levels(4, 2) == [0, 2]
    with pytest.raises(ValueError, match="num_levels"):
        short_levels(10, 11)


def test_the_search_visits_the_nearest_whole_number_of_levels():
    """S = round(0.3 T), halves up, at least 2: 8 of FLUX.1-dev's 28 (8.4; a ceiling made it 9 and the default
    3.03x multidiffusion), 15 of 50, 2 of 5 (1.5) and of 4 (1.2, raised to the two a short schedule needs)."""
    config = CDGSConfig()
    assert [config.search_levels(t) for t in (28, 50, 30, 40, 25, 5, 4, 2)] == [8, 15, 9, 12, 8, 2, 2, 2]
    assert CDGSConfig(search_fraction=0.5).search_levels(7) == 4  # 3.5: halves up
    assert CDGSConfig.full_search().search_levels(28) == 28


@pytest.mark.parametrize("cls", [DDIMScheduler, FlowMatchEulerDiscreteScheduler])
def test_on_every_level_the_short_step_is_the_schedulers_own_deterministic_step(cls):
    """DDIM at eta = 0 and FlowMatchEuler are the step the short schedule writes once in VP form: on all levels the
    two agree at every step of a trajectory."""
    scheduler = make_scheduler(cls, steps=8)
    rs = ResamplingScheduler(scheduler)
    short = ShortSchedule(rs, list(range(rs.num_steps)))
    table, kind = model_levels(scheduler)
    model = GaussianMixtureDenoiser(torch.tensor([[0.6] * 6, [-0.6] * 6]), 0.2, None, table, prediction_type=kind)
    x = torch.randn(3, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * rs.init_noise_scale
    for i in range(rs.num_steps):
        out = model(rs.model_input(x, i), rs.timesteps[i], None)
        ours = short.step(out, i, x)
        theirs = rs.step(out, i, x)
        assert torch.allclose(ours, theirs.to(ours), atol=1e-5), (i, (ours - theirs).abs().max())
        x = theirs


def test_a_short_step_lands_on_the_exact_posterior_mean_of_a_gaussian():
    """For N(m, s^2) data the exact model makes a deterministic DDIM jump from level i to j a linear map whose mean
    is known: E[x_j] = sqrt(abar_j) m for x_i drawn from the marginal at level i."""
    scheduler = make_scheduler(DDIMScheduler, steps=20)
    rs = ResamplingScheduler(scheduler)
    short = ShortSchedule(rs, [0, 7, 14])
    model = gaussian_denoiser(scheduler, 4, mean=0.5, std=0.3)
    a0 = short.abar(0)
    gen = torch.Generator().manual_seed(1)
    clean = 0.5 + 0.3 * torch.randn(20000, 4, dtype=torch.float64, generator=gen)
    x = a0**0.5 * clean + (1 - a0) ** 0.5 * torch.randn(clean.shape, dtype=torch.float64, generator=gen)
    out = model(short.model_input(x, 0), short.timesteps[0], None)
    landed = short.step(out, 0, x)
    a1 = short.abar(1)
    assert abs(float(landed.mean()) - a1**0.5 * 0.5) < 0.01
    # the marginal variance at level j: abar_j s^2 + 1 - abar_j (deterministic DDIM keeps the marginals)
    assert abs(float(landed.var()) - (a1 * 0.09 + 1 - a1)) < 0.02


def _run(config, steps=20, length=12):
    scheduler = make_scheduler(DDIMScheduler, steps=steps)
    model = GaussianMixtureDenoiser(
        torch.tensor([[0.7] * 4, [-0.7] * 4]), 0.25, None, scheduler.alphas_cumprod, prediction_type="epsilon"
    )
    comp = WindowCompositor({1: plan_windows(length, 4, 2)})
    b = config.population
    latents = torch.randn(b, length, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    result = guided_search(
        lambda w, t, rows: model(w, t, rows),
        latents,
        ResamplingScheduler(scheduler),
        comp,
        config,
        generator=torch.Generator().manual_seed(5),
        hooks=SearchHooks(progress_bar=lambda total: __import__("tqdm").tqdm(total=total, disable=True)),
    )
    return result, scheduler, comp


@pytest.mark.parametrize(
    "config",
    [CDGSConfig(), CDGSConfig.short_search(), CDGSConfig(method="multidiffusion", num_candidates=1)],
    ids=["default", "short_search", "multidiffusion"],
)
def test_the_planned_price_is_what_the_run_spends(config):
    result, scheduler, comp = _run(config)
    planned = planned_cost(scheduler, comp, config, (12,))
    assert planned.by_phase == dict(result.stats.by_phase)
    md, _, _ = _run(CDGSConfig(method="multidiffusion", num_candidates=1))
    assert planned.multidiffusion == md.stats.window_evals
    assert f"{planned.ratio:.2f}x multidiffusion's {planned.multidiffusion}" in planned.describe("cdgs")


def test_the_default_costs_under_three_multidiffusions_where_the_full_search_costs_six():
    short, *_ = _run(CDGSConfig.short_search(), steps=50, length=32)
    default, *_ = _run(CDGSConfig(), steps=50, length=32)
    full, *_ = _run(CDGSConfig.full_search(), steps=50, length=32)
    md, *_ = _run(CDGSConfig(method="multidiffusion", num_candidates=1), steps=50, length=32)
    assert short.stats.window_evals <= 2.3 * md.stats.window_evals
    assert short.stats.window_evals < default.stats.window_evals <= 3 * md.stats.window_evals
    assert full.stats.window_evals >= 6 * md.stats.window_evals


def test_ranking_by_the_prunes_inverts_only_the_last_window_again():
    """``rank_by="prunes"`` ranks by the curvatures the prunes measured: only the last window is inverted for the
    ranking (B x P rows), where ``rank_by="inversion"`` inverts every window of every candidate again."""
    config = CDGSConfig.short_search(harmonize_from=1.0, search_fraction=1.0, return_history=True)
    result, *_ = _run(config)
    assert "final" in result.stats.by_phase  # the last window was scored once finished
    assert result.stats.by_phase["final"] == config.population * 4  # P = 4 levels, one window, B candidates
    assert result.scores is not None and result.scores.shape == (1, 1)
    assert torch.isfinite(result.scores).all()
    inverted, *_ = _run(config.replace(rank_by="inversion"))
    assert inverted.stats.by_phase["final"] == config.population * 4 * 5  # every one of the 5 windows again


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(method="cdgs", composition="overlap", search_fraction=0.2), "search_fraction"),
        (dict(search_fraction=0.2, harmonize_from=1.0), "harmonisation pass"),
        (dict(search_fraction=0.0), "search_fraction"),
        (dict(rank_by="sum"), "rank_by"),
    ],
)
def test_bad_short_search_settings_are_refused_naming_the_field(changes, match):
    with pytest.raises(ValueError, match=match):
        CDGSConfig(**changes)


def test_one_window_makes_the_default_the_parents_sampler_and_keeps_a_population_asked_for():
    at_one = CDGSConfig().at_one_window()
    assert (at_one.population, at_one.effective_harmonize_from, at_one.scores_final()) == (1, 1.0, False)
    assert CDGSConfig(num_outputs=2).at_one_window().population == 2
    asked = CDGSConfig(num_candidates=3)
    assert asked.at_one_window() is asked
    assert CDGSConfig.paper_panorama().at_one_window().population == 10
