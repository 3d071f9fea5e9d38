"""The options built for coherence at length: window splicing, the free disagreement score, SpotDiffusion tiling,
the global view, the sequential baseline and its guided search, and the refill (population collapse) fix.

Each test shows an option's effect with a closed-form model: the exact-score toy chain, an i.i.d. Gaussian (whose
composed output is the same under any tiling), or the bundled demo models of the synthetic worlds.
"""

import itertools

import pytest
import torch
from diffusers import DDIMScheduler
from helpers import gaussian_denoiser, make_scheduler

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.multiscale import pool_to_window, upsample_to_latent
from cdgs_gen.pruning import (
    distinct_elites,
    overlap_costs,
    own_disagreement,
    select_paths,
    splice,
    splice_paths,
)
from cdgs_gen.toy import ToyChain
from cdgs_gen.windows import chain_overlaps, owner_windows, shifted_tiling

# -- window geometry ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("length,window,shift", [(64, 16, 0), (64, 16, 5), (70, 16, 11), (16, 16, 0)])
def test_shifted_tiling_covers_everything_and_overlaps_only_at_the_ends(length, window, shift):
    plan = shifted_tiling(length, window, shift)
    coverage = plan.coverage()
    assert (coverage >= 1).all()
    assert all(0 <= s <= length - window for s in plan.starts)
    inner = [s for s in plan.starts if s == shift or (s - shift) % window == 0]
    # interior tiles are exactly the shifted grid; only the two end windows may overlap a tile
    interior = torch.zeros(length)
    for s in inner:
        interior[s : s + window] += 1
    assert interior.max() <= 1
    assert coverage.max() <= 2


def test_shifted_tiling_wraps_without_overlap_when_the_window_divides_the_length():
    plan = shifted_tiling(64, 16, 7, circular=True)
    assert plan.num_windows == 4 and torch.equal(plan.coverage(), torch.ones(64, dtype=torch.float64))
    with pytest.raises(ValueError, match="shift"):
        shifted_tiling(64, 16, 16)


def test_owner_windows_hand_over_in_the_middle_of_each_overlap():
    plan = plan_windows(40, 16, 8)  # starts 0, 8, 16, 24
    owner = owner_windows(plan)
    assert owner.tolist() == [0] * 12 + [1] * 8 + [2] * 8 + [3] * 12
    assert chain_overlaps(plan) == [(8, 8, 0), (8, 8, 1), (8, 8, 2)]
    circ = plan_windows(32, 16, 8, circular=True)  # starts 0, 8, 16, 24; the last wraps onto the first
    assert chain_overlaps(circ)[-1] == (8, 8, 3)


# -- selection by window ----------------------------------------------------------------------------------------------


def test_overlap_costs_are_the_mean_squared_difference_on_each_overlap():
    plan = plan_windows(12, 6, 3)  # 3 windows, overlaps of 3
    g, b = 1, 2
    win = torch.randn(g * b * plan.num_windows, 2, 6, dtype=torch.float64)
    costs = overlap_costs(win, plan, axis=1, groups=g, candidates=b)
    assert costs.shape == (1, 2, 2, 2)
    w = win.reshape(b, plan.num_windows, 2, 6)
    for p, (a, c) in itertools.product(range(2), itertools.product(range(2), range(2))):
        expected = ((w[a, p, :, 3:] - w[c, p + 1, :, :3]) ** 2).mean()
        assert torch.allclose(costs[0, p, a, c], expected)
    assert torch.allclose(own_disagreement(costs)[0], costs[0].diagonal(dim1=-2, dim2=-1).sum(0))


@pytest.mark.parametrize("circular", [False, True])
def test_splice_paths_is_the_exact_minimum_over_all_paths(circular):
    torch.manual_seed(0)
    g, b, m = 2, 3, 5
    unary = torch.rand(g, b, m, dtype=torch.float64)
    costs = torch.rand(g, m if circular else m - 1, b, b, dtype=torch.float64)
    paths, total = splice_paths(unary, costs, circular=circular)
    for gi in range(g):
        best = {}
        for path in itertools.product(range(b), repeat=m):
            cost = sum(unary[gi, path[k], k] for k in range(m))
            cost += sum(costs[gi, k, path[k], path[k + 1]] for k in range(m - 1))
            if circular:
                cost += costs[gi, m - 1, path[-1], path[0]]
            end = path[-1]
            if end not in best or cost < best[end][0]:
                best[end] = (float(cost), path)
        for end in range(b):
            assert total[gi, end].item() == pytest.approx(best[end][0])
            assert tuple(paths[gi, end].tolist()) == best[end][1]


def test_splice_takes_each_segment_from_the_chosen_candidate():
    plan = plan_windows(40, 16, 8)
    latents = torch.arange(3)[:, None, None].double().expand(3, 2, 40).clone()  # candidate c is filled with c
    paths = torch.tensor([[[0, 2, 2, 1], [1, 1, 1, 1]]])  # (G=1, K=2, M=4)
    out = splice(latents, paths, owner_windows(plan), axis=2, candidates=3)
    owner = owner_windows(plan)
    assert torch.equal(out[0, 0], paths[0, 0][owner].double())
    assert torch.equal(out[1], torch.ones(2, 40, dtype=torch.float64))
    chosen = select_paths(torch.tensor([[[0, 1], [0, 1], [1, 1]]]), torch.tensor([[2.0, 1.0, 3.0]]), 2)
    assert chosen.tolist() == [[[0, 1], [1, 1]]]  # the duplicate path takes no second slot


def test_splicing_avoids_the_wall_that_whole_candidates_cannot():
    """Two candidates, each with one bad half (a wall): no whole candidate is clean, the splice is."""
    plan = plan_windows(40, 16, 8)
    good = torch.zeros(5, 1, 16, dtype=torch.float64)
    left_bad, right_bad = good.clone(), good.clone()
    left_bad[0, :, 8:] = 1.0  # candidate 0: window 0 disagrees with window 1
    right_bad[3, :, :8] = 1.0  # candidate 1: window 3 disagrees with window 2
    wins = torch.cat([left_bad[:4], right_bad[:4]])
    costs = overlap_costs(wins, plan, axis=1, groups=1, candidates=2)
    whole = own_disagreement(costs)
    assert (whole > 0).all()  # every whole candidate carries a wall
    paths, total = splice_paths(torch.zeros(1, 2, 4, dtype=torch.float64), costs)
    assert total.min().item() == 0.0
    best = paths[0, total[0].argmin()].tolist()
    assert best[0] == 1 and best[-1] == 0  # take the left from candidate 1 and the right from candidate 0


def test_distinct_elites_give_copies_no_second_slot():
    latents = torch.tensor([[1.0], [1.0], [2.0], [3.0]])
    scores = torch.tensor([[0.0, 0.0, 1.0, 2.0]])
    assert distinct_elites(scores, latents, 2).tolist() == [[0, 2]]
    assert distinct_elites(scores, latents[:1].expand(4, 1), 3).tolist() == [[0, 1, 2]]  # all equal: keep K


# -- population collapse (the refill fix) ----------------------------------------------------------------------------


def _toy_search(config, eta, seed=0, horizon=8, steps=20, quiet=None):
    chain = ToyChain(horizon)
    scheduler = make_scheduler(DDIMScheduler, steps=steps, beta_schedule="squaredcos_cap_v2")
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(config.population, horizon, generator=gen, dtype=torch.float64)
    return guided_search(
        chain.denoiser(scheduler.alphas_cumprod),
        noise,
        ResamplingScheduler(scheduler),
        chain.compositor(),
        config.replace(eta=eta),
        generator=gen,
        anchors=chain.anchors(),
        hooks=SearchHooks(progress_bar=quiet),
    )


@pytest.mark.parametrize(
    "overrides,eta",
    [({"max_resample": 1}, 0.0), ({"pruning_end": 1.0}, 0.0), ({"pruning_end": 1.0}, 1.0)],
)
def test_refilled_copies_diverge_and_outputs_are_distinct(overrides, eta, quiet):
    """The issue's reproduction: B=10, K=4, four outputs; before the fix 1 or 2 distinct outputs came back."""
    config = CDGSConfig(num_candidates=10, elite_fraction=0.4, num_outputs=4, **overrides)
    result = _toy_search(config, eta, quiet=quiet)
    distinct = {tuple(row.tolist()) for row in result.latents}
    assert len(distinct) == 4


def test_ancestral_step_keeps_the_marginal_of_gaussian_data():
    scheduler = make_scheduler(DDIMScheduler, steps=10)
    wrapped = ResamplingScheduler(scheduler)
    model = gaussian_denoiser(scheduler, 1, mean=0.5, std=0.3)
    i = 3
    abar_i, abar_n = wrapped.abar(i), float(wrapped.adapter.abar_to[i])
    gen = torch.Generator().manual_seed(0)
    x0 = 0.5 + 0.3 * torch.randn(200_000, 1, generator=gen, dtype=torch.float64)
    x = abar_i**0.5 * x0 + (1 - abar_i) ** 0.5 * torch.randn(x0.shape, generator=gen, dtype=torch.float64)
    out = model(x, scheduler.timesteps[i])
    nxt = wrapped.ancestral_step(out, i, x, gen)
    assert nxt.mean().item() == pytest.approx(abar_n**0.5 * 0.5, abs=3e-3)
    assert nxt.var().item() == pytest.approx(abar_n * 0.09 + 1 - abar_n, rel=1e-2)
    det = wrapped.step(out, i, x)
    assert not torch.allclose(nxt, det)  # it does add noise where DDIM eta=0 adds none


# -- cheaper evaluations and compositions ----------------------------------------------------------------------------


def _gaussian_field_search(config, quiet, length=64, window=16, stride=8):
    """An i.i.d. Gaussian per position: every window model agrees, so the composed result is tiling-independent."""
    scheduler = make_scheduler(DDIMScheduler, steps=10)
    model = gaussian_denoiser(scheduler, window * 2)
    compositor = WindowCompositor({2: plan_windows(length, window, stride)})
    gen = torch.Generator().manual_seed(3)
    noise = torch.randn(config.population, 2, length, generator=gen)
    result = guided_search(
        lambda w, t, rows: model(w.reshape(w.shape[0], -1), t).reshape(w.shape),
        noise,
        ResamplingScheduler(scheduler),
        compositor,
        config,
        generator=gen,
        hooks=SearchHooks(progress_bar=quiet),
    )
    return result


def test_spotdiffusion_equals_multidiffusion_on_a_local_model_at_fewer_evaluations(quiet):
    md = _gaussian_field_search(CDGSConfig(method="multidiffusion", num_candidates=1), quiet)
    spot = _gaussian_field_search(CDGSConfig(method="spotdiffusion", num_candidates=1), quiet)
    assert torch.allclose(spot.latents, md.latents, atol=1e-5)
    # 7 overlapping windows per step against 4-5 shifted tiles
    assert spot.stats.window_evals < 0.75 * md.stats.window_evals
    assert spot.stats.model_calls == md.stats.model_calls == 10


def test_pooling_and_upsampling_keep_the_coarse_band():
    comp = WindowCompositor({2: plan_windows(64, 16, 8)})
    x = torch.linspace(-1, 1, 64, dtype=torch.float64).expand(1, 3, 64).clone()
    pooled = pool_to_window(x, comp)
    assert pooled.shape == (1, 3, 16)
    assert torch.allclose(pooled[0, 0], x[0, 0].reshape(16, 4).mean(1))
    const = torch.full((1, 3, 16), 0.25, dtype=torch.float64)
    assert torch.allclose(upsample_to_latent(const, comp), torch.full((1, 3, 64), 0.25, dtype=torch.float64))


def test_global_view_costs_one_row_per_candidate_and_evaluation(quiet):
    plain = _gaussian_field_search(CDGSConfig(method="multidiffusion", num_candidates=2, num_outputs=2), quiet)
    view = _gaussian_field_search(
        CDGSConfig(method="multidiffusion", num_candidates=2, num_outputs=2, global_view_end=0.5), quiet
    )
    assert view.stats.by_phase["global"] == 2 * 5  # steps 0..4 of 10 are below progress 0.5
    assert not torch.allclose(view.latents, plain.latents)


# -- the sequential baseline and its guided search -------------------------------------------------------------------


def test_sequential_windows_continue_their_finished_neighbours(quiet):
    """What a window finishes is never changed by later windows (they hold it as anchors)."""
    snapshots = []

    def record(m, clean):
        snapshots.append(clean.clone())

    scheduler = make_scheduler(DDIMScheduler, steps=10)
    model = gaussian_denoiser(scheduler, 16 * 2)
    plan = plan_windows(40, 16, 8)
    comp = WindowCompositor({2: plan})
    gen = torch.Generator().manual_seed(0)
    result = guided_search(
        lambda w, t, rows: model(w.reshape(w.shape[0], -1), t).reshape(w.shape),
        torch.randn(1, 2, 40, generator=gen),
        ResamplingScheduler(scheduler),
        comp,
        CDGSConfig(method="sequential", num_candidates=1, max_resample=2),
        generator=gen,
        hooks=SearchHooks(estimate_callback=record, progress_bar=quiet),
    )
    assert len(snapshots) == plan.num_windows
    for m in range(1, plan.num_windows):
        done = plan.starts[m - 1] + 16
        assert torch.equal(snapshots[m][..., :done], snapshots[m - 1][..., :done])
    assert torch.equal(result.latents, snapshots[-1])
    assert result.stats.window_evals == plan.num_windows * sum(
        CDGSConfig(max_resample=2).resample_at(i, 10) for i in range(10)
    )


def test_method_defaults_resolve_composition_and_resampling():
    assert CDGSConfig().effective_composition == "sequential" and CDGSConfig().effective_max_resample == 1
    assert CDGSConfig(method="resample").effective_max_resample == 10
    assert CDGSConfig(composition="overlap").effective_max_resample == 10  # parallel cdgs keeps the paper's U_T
    assert CDGSConfig(method="multidiffusion").effective_composition == "overlap"
    assert CDGSConfig(method="spotdiffusion", composition="overlap").effective_composition == "spot"
    paper = CDGSConfig.paper_panorama()
    assert (paper.effective_composition, paper.effective_max_resample, paper.num_inversion_steps(50)) == (
        "overlap",
        10,
        25,
    )
    with pytest.raises(ValueError, match="composition"):
        CDGSConfig(composition="zigzag")


def test_inversion_never_visits_a_zero_snr_level(quiet):
    """CogVideoX's schedule ends its noise side at abar = 0; inverting every level must not divide by zero."""
    from diffusers import CogVideoXDDIMScheduler

    scheduler = make_scheduler(
        CogVideoXDDIMScheduler, steps=6, rescale_betas_zero_snr=True, timestep_spacing="trailing"
    )
    wrapped = ResamplingScheduler(scheduler)
    assert wrapped.abar(0) == 0.0
    model = gaussian_denoiser(scheduler, 8)
    comp = WindowCompositor({1: plan_windows(8, 8, 4)})
    config = CDGSConfig(method="multidiffusion", num_candidates=2, inversion_steps=None, inversion_fraction=1.0)
    from cdgs_gen.population import score_candidates

    scores = score_candidates(lambda w, t, rows: model(w, t), torch.randn(2, 8), wrapped, comp, config)
    assert torch.isfinite(scores).all()
    assert comp.stats.window_evals == 2 * 5  # 5 of the 6 levels: the zero-SNR one is left out


def _sequential_snapshots(plans, shape, quiet):
    scheduler = make_scheduler(DDIMScheduler, steps=8)
    comp = WindowCompositor(plans)
    window_numel = 1
    for size in comp.window_shape(shape):
        window_numel *= size
    model = gaussian_denoiser(scheduler, window_numel)
    snapshots = []
    gen = torch.Generator().manual_seed(0)
    result = guided_search(
        lambda w, t, rows: model(w.reshape(w.shape[0], -1), t).reshape(w.shape),
        torch.randn(*shape, generator=gen),
        ResamplingScheduler(scheduler),
        comp,
        CDGSConfig(method="sequential", num_candidates=1),
        generator=gen,
        hooks=SearchHooks(estimate_callback=lambda m, clean: snapshots.append(clean.clone()), progress_bar=quiet),
    )
    return comp, snapshots, result


def test_sequential_closes_a_circular_chain_on_its_first_window(quiet):
    plans = {2: plan_windows(32, 16, 8, circular=True)}  # window 3 covers 24..31 and wraps onto 0..7
    comp, snaps, result = _sequential_snapshots(plans, (1, 2, 32), quiet)
    assert comp.num_windows == 4
    for later in snaps[1:]:
        assert torch.equal(later[..., :16], snaps[0][..., :16])  # what window 0 made is held by the wrapping window
    assert torch.isfinite(result.latents).all() and result.latents.abs().sum(dim=1).min() > 0


def test_sequential_runs_a_grid_of_windows_in_raster_order(quiet):
    plans = {2: plan_windows(12, 8, 4), 3: plan_windows(16, 8, 4)}  # 2 x 3 windows over a tall panorama
    comp, snaps, result = _sequential_snapshots(plans, (1, 2, 12, 16), quiet)
    assert len(snaps) == comp.num_windows == 6
    filled = [(s != 0).float().mean().item() for s in snaps]
    assert filled == sorted(filled) and filled[-1] == 1.0  # every window adds positions, and all are covered
    # after the first row of windows (rows 0..7, all columns) the second row holds them: they never change again
    assert torch.equal(snaps[2][..., :8, :], snaps[-1][..., :8, :])
    assert not torch.equal(snaps[2][..., 8:, :], snaps[-1][..., 8:, :])  # the rows below were still to come


def test_sequential_step_callback_sees_every_step_of_every_window_on_the_canvas(quiet):
    """diffusers' meaning in the sequential loop: one call per denoising step of every window, the step's own index
    and timestep; ``latents`` is the canvas (finished positions clean, the window at its level, the rest the starting
    noise). A change returned at a finished position is what the output holds there."""
    scheduler = make_scheduler(DDIMScheduler, steps=5)
    model = gaussian_denoiser(scheduler, 16 * 2)
    plan = plan_windows(40, 16, 8)
    comp = WindowCompositor({2: plan})
    noise = torch.randn(1, 2, 40, generator=torch.Generator().manual_seed(3))
    calls, finished = [], []

    def record(i, t, canvas):
        calls.append((i, float(t), canvas.clone()))
        if len(calls) == 2 * 5:  # the last step of window 1: overwrite position 0 (finished by window 0)
            canvas = canvas.clone()
            canvas[..., 0] = 7.0
            return canvas
        return None

    result = guided_search(
        lambda w, t, rows: model(w.reshape(w.shape[0], -1), t).reshape(w.shape),
        noise.clone(),
        ResamplingScheduler(scheduler),
        comp,
        CDGSConfig(method="sequential", num_candidates=1),
        generator=torch.Generator().manual_seed(0),
        hooks=SearchHooks(
            step_callback=record, estimate_callback=lambda k, clean: finished.append(clean.clone()), progress_bar=quiet
        ),
    )
    timesteps = [float(t) for t in scheduler.timesteps]
    assert [(i, t) for i, t, _ in calls] == [(i, timesteps[i]) for _ in range(plan.num_windows) for i in range(5)]
    for k in range(plan.num_windows):
        start = int(plan.starts[k])
        for i in range(5):
            canvas = calls[k * 5 + i][2]
            assert torch.equal(canvas[..., start + 16 :], noise[..., start + 16 :])  # still to come
            if k:
                assert torch.equal(canvas[..., :start], finished[k - 1][..., :start])  # finished, clean
    assert float(result.latents[..., 0].min()) == 7.0 == float(result.latents[..., 0].max())
