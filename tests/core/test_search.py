import pytest
import torch
from diffusers import (
    CogVideoXDPMScheduler,
    DDIMScheduler,
    DPMSolverMultistepScheduler,
    EulerAncestralDiscreteScheduler,
)
from helpers import ALL_SUPPORTED, gaussian_denoiser, make_scheduler, model_levels

from cdgs_gen import (
    CDGSConfig,
    ResamplingScheduler,
    SearchHooks,
    WindowCompositor,
    guided_search,
    plan_windows,
    score_candidates,
)
from cdgs_gen.toy import ToyChain


def _search(
    model,
    latents,
    scheduler_cls,
    config,
    seed,
    plans,
    steps=20,
    eta=0.0,
    quiet=None,
    anchors=None,
    max_batch=None,
    scheduler_config=None,
):
    scheduler = make_scheduler(scheduler_cls, steps=steps, **(scheduler_config or {}))
    comp = WindowCompositor(plans, max_batch=max_batch)
    gen = torch.Generator().manual_seed(seed)
    result = guided_search(
        model(scheduler),
        latents.clone(),
        ResamplingScheduler(scheduler),
        comp,
        config.replace(eta=eta),
        generator=gen,
        anchors=anchors,
        hooks=SearchHooks(progress_bar=quiet),
    )
    return result, comp


@pytest.mark.parametrize(
    "cls,eta",
    [
        (DDIMScheduler, 0.0),
        (DDIMScheduler, 0.7),
        (EulerAncestralDiscreteScheduler, 0.0),
        (DPMSolverMultistepScheduler, 0.0),
    ],
)
def test_one_window_covering_everything_equals_plain_sampling(cls, eta, quiet):
    scheduler = make_scheduler(cls, steps=15)
    model = gaussian_denoiser(scheduler, 8)
    x = torch.randn(3, 8) * scheduler.init_noise_sigma
    gen = torch.Generator().manual_seed(7)
    plain = x.clone()
    kwargs = {"eta": eta} if cls is DDIMScheduler else {}
    for t in scheduler.timesteps:
        out = model(scheduler.scale_model_input(plain, t), t)
        plain = scheduler.step(out, t, plain, generator=gen, **kwargs).prev_sample
    scheduler2 = make_scheduler(cls, steps=15)
    gen2 = torch.Generator().manual_seed(7)
    comp = WindowCompositor({1: plan_windows(8, 8, 4)})
    result = guided_search(
        gaussian_denoiser(scheduler2, 8),
        x.clone(),
        ResamplingScheduler(scheduler2),
        comp,
        CDGSConfig(method="multidiffusion", num_candidates=3, num_outputs=3, final_scoring="never", eta=eta),
        generator=gen2,
        hooks=SearchHooks(progress_bar=quiet),
    )
    assert torch.equal(result.latents, plain)


def test_u_equal_one_is_no_resampling(quiet):
    chain = ToyChain(8)
    x = torch.randn(4, 8, dtype=torch.float64)
    plans = {1: plan_windows(8, 2, 1)}
    common = dict(num_candidates=4, num_outputs=4, final_scoring="never")
    md, _ = _search(
        lambda s: chain.denoiser(s.alphas_cumprod),
        x,
        DDIMScheduler,
        CDGSConfig(method="multidiffusion", **common),
        3,
        plans,
        eta=1.0,
        quiet=quiet,
    )
    rs, comp = _search(
        lambda s: chain.denoiser(s.alphas_cumprod),
        x,
        DDIMScheduler,
        CDGSConfig(method="resample", max_resample=1, **common),
        3,
        plans,
        eta=1.0,
        quiet=quiet,
    )
    assert torch.equal(md.latents, rs.latents)
    assert rs.stats.window_evals == 20 * 4 * 7


def test_ddim_step_on_averaged_eps_equals_average_of_window_steps():
    scheduler = make_scheduler(DDIMScheduler, steps=10)
    comp = WindowCompositor({2: plan_windows(20, 8, 4)})
    x = torch.randn(2, 3, 20, dtype=torch.float64)
    eps_windows = torch.randn(2 * comp.num_windows, 3, 8, dtype=torch.float64)  # windows disagree on overlaps
    t = scheduler.timesteps[4]
    composed = scheduler.step(comp.merge(eps_windows, 2), t, x, eta=0.0).prev_sample
    per_window = scheduler.step(eps_windows, t, comp.split(x), eta=0.0).prev_sample
    assert torch.allclose(composed, comp.merge(per_window, 2), atol=1e-12)


def test_same_seed_same_result_bit_for_bit_and_other_seed_differs(quiet):
    chain = ToyChain(6)
    x = torch.randn(10, 6, dtype=torch.float64)
    cfg = CDGSConfig(method="cdgs", num_candidates=5, num_outputs=2, max_resample=3, pruning_end=1.0)
    runs = [
        _search(
            lambda s: chain.denoiser(s.alphas_cumprod),
            x,
            DDIMScheduler,
            cfg,
            seed,
            {1: plan_windows(6, 2, 1)},
            eta=1.0,
            quiet=quiet,
        )[0]
        for seed in (11, 11, 12)
    ]
    assert torch.equal(runs[0].latents, runs[1].latents) and torch.equal(runs[0].scores, runs[1].scores)
    assert not torch.equal(runs[0].latents, runs[2].latents)


def test_max_batch_does_not_change_the_result(quiet):
    chain = ToyChain(9)
    x = torch.randn(6, 9, dtype=torch.float64)
    cfg = CDGSConfig(method="cdgs", num_candidates=3, max_resample=2)
    args = (lambda s: chain.denoiser(s.alphas_cumprod), x, DDIMScheduler, cfg, 0, {1: plan_windows(9, 2, 1)})
    full, _ = _search(*args, eta=1.0, quiet=quiet)
    chunked, _ = _search(*args, eta=1.0, quiet=quiet, max_batch=5)
    assert torch.equal(full.latents, chunked.latents)
    assert chunked.stats.model_calls > full.stats.model_calls
    assert chunked.stats.window_evals == full.stats.window_evals


@pytest.mark.parametrize("cls", ALL_SUPPORTED)
def test_every_supported_scheduler_finds_coherent_chains(cls, quiet):
    chain = ToyChain(6)
    trials, b = 12, 6
    cfg = CDGSConfig(method="cdgs", num_candidates=b, max_resample=4, pruning_end=1.0, inversion_steps=4)
    scheduler = make_scheduler(cls, steps=20)
    x = torch.randn(trials * b, 6, dtype=torch.float64) * ResamplingScheduler(scheduler).init_noise_scale
    result, _ = _search(
        lambda s: chain.denoiser(*model_levels(s)),
        x,
        cls,
        cfg,
        0,
        {1: plan_windows(6, 2, 1)},
        eta=1.0 if cls in (DDIMScheduler, CogVideoXDPMScheduler) else 0.0,  # the schedulers whose step reads eta
        quiet=quiet,
        anchors=chain.anchors(),
    )
    assert result.latents.shape == (trials, 6)
    assert chain.success(result.latents).float().mean() >= 0.75


def test_cdgs_beats_multidiffusion_on_the_toy_chain(quiet):
    chain = ToyChain(10)
    trials = 40
    rates = {}
    for method, b in (("multidiffusion", 1), ("cdgs", 10)):
        x = torch.randn(trials * b, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        cfg = CDGSConfig(method=method, num_candidates=b)
        res, _ = _search(
            lambda s: chain.denoiser(s.alphas_cumprod),
            x,
            DDIMScheduler,
            cfg,
            1,
            {1: plan_windows(10, 2, 1)},
            steps=50,
            eta=1.0,
            quiet=quiet,
            anchors=chain.anchors(),
            scheduler_config={"beta_schedule": "squaredcos_cap_v2"},
        )
        rates[method] = chain.success(res.latents).float().mean().item()
    assert rates["multidiffusion"] < 0.4
    assert rates["cdgs"] > 0.9


def test_anchors_hold_their_clean_values_at_the_end(quiet):
    chain = ToyChain(7, anchor_value=0.1)
    x = torch.randn(4, 7, dtype=torch.float64)
    res, _ = _search(
        lambda s: chain.denoiser(s.alphas_cumprod),
        x,
        DDIMScheduler,
        CDGSConfig(method="resample", num_candidates=2, max_resample=3),
        0,
        {1: plan_windows(7, 2, 1)},
        eta=1.0,
        quiet=quiet,
        anchors=chain.anchors(),
    )
    assert torch.equal(res.latents[:, [0, -1]], torch.full((2, 2), 0.1, dtype=torch.float64))


def test_history_records_pruning_in_the_configured_window_and_outputs_best_first(quiet):
    chain = ToyChain(6)
    x = torch.randn(2 * 5, 6, dtype=torch.float64)
    cfg = CDGSConfig.paper_panorama(
        num_candidates=5,
        elite_fraction=0.4,
        max_resample=2,
        exploration_end=0.2,
        pruning_end=0.5,
        num_outputs=3,
        return_history=True,
    )
    scheduler = make_scheduler(DDIMScheduler, steps=10)
    comp = WindowCompositor({1: plan_windows(6, 2, 1)})
    model = chain.denoiser(scheduler.alphas_cumprod)
    rs = ResamplingScheduler(scheduler)
    res = guided_search(
        model,
        x,
        rs,
        comp,
        cfg.replace(eta=1.0),
        generator=torch.Generator().manual_seed(0),
        hooks=SearchHooks(progress_bar=quiet),
    )
    pruned = [r.step for r in res.history if r.pruned]
    assert pruned == [2, 3, 4]  # 0.2 <= i / 10 < 0.5
    first = next(r for r in res.history if r.pruned)
    # K = 2 elites per group of 5: copies 3 + 2, best first, group offsets 0 and 5
    for g in range(2):
        scores = torch.tensor(first.scores[g])
        best = torch.argsort(scores, stable=True)[:2].tolist()
        assert first.survivors[5 * g : 5 * g + 5] == [best[0] + 5 * g] * 3 + [best[1] + 5 * g] * 2
    assert res.latents.shape == (2 * 3, 6)
    assert (res.scores[:, 1:] >= res.scores[:, :-1]).all()
    assert set(res.stats.by_phase) == {"sample", "prune", "final"}
    assert comp.stats.window_evals == 0  # the run counted on its own copy: the caller's compositor is untouched
    again = score_candidates(model, res.latents, rs, comp, cfg).reshape(2, 3)
    assert torch.allclose(again, res.scores)
    assert set(comp.stats.by_phase) == {"prune"}  # the scoring called here (its default phase), on this compositor


def test_nfe_matches_the_closed_form_count(quiet):
    chain = ToyChain(6)
    steps, b, m = 10, 4, 5
    cfg = CDGSConfig.paper_panorama(
        num_candidates=b, max_resample=3, exploration_end=0.2, pruning_end=0.5, inversion_steps=3
    )
    res, comp = _search(
        lambda s: chain.denoiser(s.alphas_cumprod),
        torch.randn(b, 6, dtype=torch.float64),
        DDIMScheduler,
        cfg,
        0,
        {1: plan_windows(6, 2, 1)},
        steps=steps,
        eta=1.0,
        quiet=quiet,
    )
    from cdgs_gen import resample_count

    sampling = sum(resample_count("paper", i, steps, 3) for i in range(steps)) * b * m
    pruning = 3 * b * m * 3  # steps 2, 3, 4 prune with P = 3
    final = b * m * 3
    assert res.stats.by_phase == {"sample": sampling, "prune": pruning, "final": final}


@pytest.mark.parametrize(
    "changes,match",
    [
        (dict(method="greedy"), "method"),
        (dict(num_candidates=0), "num_candidates"),
        (dict(elite_fraction=0.0), "elite_fraction"),
        (dict(elite_fraction=1.5), "elite_fraction"),
        (dict(max_resample=-1), "max_resample"),
        (dict(exploration_end=0.6, pruning_end=0.5), "pruning_end"),
        (dict(pruning_end=1.2), "pruning_end"),
        (dict(inversion_steps=0), "inversion_steps"),
        (dict(inversion_steps="four"), "inversion_steps"),  # a string other than "auto"
        (dict(inversion_fraction=0), "inversion_fraction"),
        (dict(inversion_depth=0.0), "inversion_depth"),
        (dict(inversion_depth=1.5), "inversion_depth"),
        (dict(final_inversion_depth=-0.1), "final_inversion_depth"),
        (dict(score_aggregation="median"), "score_aggregation"),
        (dict(final_scoring="sometimes"), "final_scoring"),
        (dict(num_candidates=4, num_outputs=11), "num_outputs"),  # None: B grows to hold the outputs
        (dict(eta=-1.0), "eta"),
        (dict(resample_schedule="linear"), "resample_schedule"),
    ],
)
def test_config_rejects_bad_values(changes, match):
    with pytest.raises(ValueError, match=match):
        CDGSConfig(**changes).validated()


def test_population_must_divide_into_groups(quiet):
    scheduler = make_scheduler(DDIMScheduler, steps=5)
    with pytest.raises(ValueError, match="multiple of num_candidates"):
        guided_search(
            gaussian_denoiser(scheduler, 4),
            torch.randn(5, 4),
            ResamplingScheduler(scheduler),
            WindowCompositor({1: plan_windows(4, 4, 1)}),
            CDGSConfig(num_candidates=2),
            hooks=SearchHooks(progress_bar=quiet),
        )


def test_paper_presets_follow_the_paper():
    pano, video = CDGSConfig.paper_panorama(), CDGSConfig.paper_video()
    assert (pano.num_candidates, pano.max_resample, pano.exploration_end, pano.pruning_end, pano.num_elites) == (
        10,
        10,
        0.2,
        0.5,
        4,
    )
    assert (video.exploration_end, video.pruning_end) == (0.3, 0.6)
    assert pano.num_inversion_steps(50) == 25 and video.num_inversion_steps(30) == 15
    assert pano.inversion_stride(50) == 1 and video.inversion_stride(30) == 1  # consecutive steps


@pytest.mark.parametrize(
    "steps, levels",
    [
        (50, [49, 41, 33]),  # 0.3 of the panorama schedule in 3 levels (stride 8)
        (30, [29, 25, 21]),  # 0.3 of the video schedule (stride 4)
        (24, [23, 19, 15]),  # the shortest schedule where 3 levels keep a stride of 4
        (22, [21, 19, 17, 15]),  # below it: 4 levels, as before stop 50
        (9, [8, 7, 6, 5]),  # Z-Image-Turbo's 9 steps: 4 consecutive levels, where 3 would span less
        (6, [5, 4, 3, 2]),  # a short schedule: consecutive steps
    ],
)
def test_the_default_inversion_spans_0_3_of_the_schedule_in_three_levels_from_24_steps_else_four(steps, levels):
    from cdgs_gen.population import inversion_levels

    scheduler = ResamplingScheduler(make_scheduler(DDIMScheduler, steps=steps))
    assert inversion_levels(scheduler, CDGSConfig()) == levels
    # the final ranking chooses among finished candidates whose layout the prunes fixed: P steps at the clean end
    assert inversion_levels(scheduler, CDGSConfig(), "final") == list(range(steps - 1, steps - 1 - len(levels), -1))
    assert CDGSConfig(inversion_steps=4).num_inversion_steps(steps) == 4  # the previous default, on request
    assert inversion_levels(scheduler, CDGSConfig(final_inversion_depth=0.3), "final") == levels
    # the paper's and the consecutive form: P steps from the clean end
    p = CDGSConfig(inversion_depth=None).num_inversion_steps(steps)
    assert inversion_levels(scheduler, CDGSConfig(inversion_depth=None)) == list(range(steps - 1, steps - 1 - p, -1))
    assert inversion_levels(scheduler, CDGSConfig.paper_panorama()) == list(
        range(steps - 1, steps - 1 - steps // 2, -1)
    )


def test_a_deep_inversion_curvature_is_the_ddim_inversion_through_its_levels():
    """The strided inversion is Eq. 4 along the DDIM inversion path through the levels it names: on the exact
    Gaussian denoiser the curvature equals :func:`inversion_curvature` called with those levels' noise levels."""
    from cdgs_gen.population import score_candidates
    from cdgs_gen.pruning import inversion_curvature

    sched = make_scheduler(DDIMScheduler, steps=50)
    wrapped = ResamplingScheduler(sched)
    model = gaussian_denoiser(sched, 8)
    comp = WindowCompositor({1: plan_windows(8, 8, 4)})
    clean = torch.randn(3, 8, generator=torch.Generator().manual_seed(0))
    scores = score_candidates(lambda w, t, rows: model(w, t), clean, wrapped, comp, CDGSConfig())
    levels = [49, 41, 33]
    expected = inversion_curvature(
        lambda w, t, rows: model(w, t),
        clean,
        comp.rows(3, clean.device),
        [wrapped.abar(k) for k in levels],
        [wrapped.timesteps[k] for k in levels],
    )
    torch.testing.assert_close(scores, expected)
    consecutive = CDGSConfig(inversion_depth=None, inversion_steps=3)  # the default's P, at consecutive steps
    shallow = score_candidates(lambda w, t, rows: model(w, t), clean, wrapped, comp, consecutive)
    assert not torch.allclose(scores, shallow)  # the depth is what changed
    # the final ranking's phase reads final_inversion_depth (None: consecutive steps), the same as a shallow prune
    final = score_candidates(lambda w, t, rows: model(w, t), clean, wrapped, comp, CDGSConfig(), phase="final")
    torch.testing.assert_close(final, shallow)


def _order(length, window, stride, fixed_positions, circular=False):
    from cdgs_gen.sequential import window_order

    comp = WindowCompositor({1: plan_windows(length, window, stride, circular=circular)})
    fixed = torch.zeros(1, length, dtype=torch.bool)
    fixed[0, list(fixed_positions)] = True
    return window_order(comp, fixed)


def test_sequential_windows_grow_outward_from_the_anchors():
    # windows of 2 at stride 2 over 10 positions: [0,1] [2,3] [4,5] [6,7] [8,9]
    assert _order(10, 2, 2, []) == [0, 1, 2, 3, 4]  # nothing fixed: left to right
    assert _order(10, 2, 2, [0]) == [0, 1, 2, 3, 4]  # a left-edge anchor: left to right
    assert _order(10, 2, 2, [4, 5]) == [2, 1, 3, 0, 4]  # a centre anchor: outward, ties to the left first
    assert _order(10, 2, 2, [5]) == [2, 3, 1, 4, 0]  # nearest first: [6, 7] is 1 away, [2, 3] 2
    assert _order(10, 2, 2, [9]) == [4, 3, 2, 1, 0]  # a right-edge anchor: right to left
    # two anchored runs on windows that do not overlap: no window can make the link where two pieces would meet,
    # so grown from the first run only, the second met by the window that reaches it
    assert _order(10, 2, 2, [4, 5, 9]) == [2, 1, 3, 4, 0]  # [8, 9] holds 9: before [0, 1], as near
    assert _order(10, 2, 2, [0, 9]) == [0, 1, 2, 3, 4]  # a chain held at both ends: left to right
    assert _order(6, 2, 1, [0, 5]) == [0, 1, 2, 3, 4]  # windows of 2 at stride 1: no room to bridge either
    # windows of 4 at stride 2 over 16, the first 4 and the last 6 held: grown from both, nearest first, and the
    # pieces meet in [4, 8), which bridge_shift moves to [5, 9)
    assert _order(16, 4, 2, [*range(4), *range(10, 16)]) == [0, 5, 6, 1, 4, 2, 3]
    # windows of 4 at stride 2 over 13 (a video's latent frames), the first 4 and the last 4 held: the window that
    # holds three of the keyframes comes before the one holding one, so the gap left in the middle is bridged
    assert _order(13, 4, 2, [0, 1, 2, 3, 9, 10, 11, 12])[:4] == [0, 5, 4, 1]
    # a 360-degree plan: the windows across the seam are next to an anchor at the left edge
    assert _order(10, 2, 2, [0], circular=True)[:3] == [0, 4, 1]  # [8, 9] is 1 away across the seam


def test_a_centre_anchor_is_continued_on_both_sides(quiet):
    """Toy chain of 9 (middle values +-0.75), only the middle value held, at +0.75: the sequential loop grows from it,
    so both halves take its sign. Generated left to right, the left half would come before the anchor is seen: with
    the ends held too (the first anchored run is then the left end, so the order is left to right), 46 % of these
    chains come out positive throughout (same seeds, U = 5)."""
    from cdgs_gen import Anchors

    chain = ToyChain(9)
    trials = 24
    mask = torch.zeros(1, 9, dtype=torch.bool)
    mask[0, 4] = True
    values = torch.zeros(1, 9, dtype=torch.float64)
    values[0, 4] = 0.75
    x = torch.randn(trials, 9, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    res, comp = _search(
        lambda s: chain.denoiser(s.alphas_cumprod),
        x,
        DDIMScheduler,
        CDGSConfig(method="sequential", num_candidates=1, max_resample=5),
        0,
        {1: plan_windows(9, 2, 1)},
        steps=30,
        quiet=quiet,
        anchors=Anchors(mask=mask, values=values),
        scheduler_config={"beta_schedule": "squaredcos_cap_v2"},
    )
    assert torch.equal(res.latents[:, 4], torch.full((trials,), 0.75, dtype=torch.float64))
    same_sign = (res.latents[:, 1:8] > 0).all(dim=1).float().mean()
    assert same_sign >= 0.9


def test_a_window_wholly_inside_the_anchors_makes_no_model_call(quiet):
    chain = ToyChain(6)
    mask = torch.zeros(1, 6, dtype=torch.bool)
    mask[0, :2] = True  # the first window [0, 1] is fixed
    from cdgs_gen import Anchors

    anchors = Anchors(mask=mask, values=torch.full((1, 6), 0.3, dtype=torch.float64))
    x = torch.randn(2, 6, dtype=torch.float64)
    res, comp = _search(
        lambda s: chain.denoiser(s.alphas_cumprod),
        x,
        DDIMScheduler,
        CDGSConfig(method="sequential", num_candidates=1),
        0,
        {1: plan_windows(6, 2, 2)},  # three windows
        steps=10,
        quiet=quiet,
        anchors=anchors,
    )
    assert res.stats.by_phase["sample"] == 2 * 2 * 10  # two candidates x two windows x ten steps
    assert torch.equal(res.latents[:, :2], torch.full((2, 2), 0.3, dtype=torch.float64))


def test_the_score_counts_a_windows_disagreement_with_an_anchor():
    """Pruning and the final ranking score every window, anchored positions included: a chain that flips sign right
    next to a held middle value scores worse on exactly the windows that touch it."""
    chain = ToyChain(6)
    scheduler = make_scheduler(DDIMScheduler, steps=20, beta_schedule="squaredcos_cap_v2")
    comp = WindowCompositor({1: plan_windows(6, 2, 1)})  # windows (0,1) (1,2) (2,3) (3,4) (4,5)
    m = chain.mode
    agrees = torch.tensor([[0.0, m, m, m, m, 0.0]], dtype=torch.float64)  # position 2 is the anchor, +mode
    flips = torch.tensor([[0.0, -m, m, -m, -m, 0.0]], dtype=torch.float64)  # disagrees with it on both sides
    cfg = CDGSConfig(method="cdgs", num_candidates=2, inversion_steps=6)
    scores = score_candidates(
        chain.denoiser(scheduler.alphas_cumprod),
        torch.cat([agrees, flips]),
        ResamplingScheduler(scheduler),
        comp,
        cfg,
        per_window=True,
    )
    touching = [1, 2]
    assert (scores[1, touching] > scores[0, touching] + 1e-3).all()
    # the windows away from the anchor are in distribution for both (the world is symmetric in the sign)
    assert torch.allclose(scores[1, [0, 3, 4]], scores[0, [0, 3, 4]], rtol=1e-6, atol=1e-9)
    assert scores[1].sum() > scores[0].sum()


def test_the_default_ranking_scores_a_candidate_by_its_worst_window():
    """The default ranks the finished candidates by their worst window's curvature (``score_aggregation="max"``): the
    score it returns is the largest per-window score of the returned sample, not their sum; the paper's preset keeps
    the sum."""
    chain = ToyChain(6)
    scheduler = make_scheduler(DDIMScheduler, steps=12, beta_schedule="squaredcos_cap_v2")
    comp = WindowCompositor({1: plan_windows(6, 2, 1)})
    config = CDGSConfig(num_candidates=3)
    assert config.score_aggregation == "max" and CDGSConfig.paper_panorama().score_aggregation == "sum"
    gen = torch.Generator().manual_seed(3)
    model = chain.denoiser(scheduler.alphas_cumprod)
    result = guided_search(
        model,
        torch.randn(3, 6, dtype=torch.float64, generator=gen),
        ResamplingScheduler(scheduler),
        comp,
        config,
        generator=gen,
    )
    per_window = score_candidates(model, result.latents, ResamplingScheduler(scheduler), comp, config, per_window=True)
    assert per_window.shape == (1, comp.num_windows)
    assert result.scores.shape == (1, 1)
    assert torch.allclose(result.scores[0, 0].double(), per_window[0].amax().double(), rtol=1e-5)
    assert per_window[0].sum() > per_window[0].amax() * 1.5  # the sum would be a different number


# -- the free score of the sequential search (prune_score="disagreement") -------------------------------------------


def test_held_disagreement_is_the_mean_squared_difference_on_the_held_positions():
    from cdgs_gen.sequential import _Window, held_disagreement

    held = torch.tensor([[True, True, False, False], [False, False, False, False]])
    values = torch.tensor([[1.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    window = _Window(0, 0, None, (), held, values)
    x0 = torch.tensor([[1.5, -1.0, 9.0, -9.0], [3.0, 3.0, 3.0, 3.0]])
    # row 0: ((0.5)^2 + 0^2) / 2 over its two held positions, the free ones ignored; row 1 holds none: 0
    assert held_disagreement(x0, window).tolist() == [0.125, 0.0]


def test_the_sequential_disagreement_score_prunes_without_a_model_call_and_finds_chains(quiet):
    """On the toy chain at 4 steps (10 signs, windows of 2 at stride 1, each holding its left neighbour), pruning and
    ranking by how far each window's Tweedie estimates stray from the position it holds costs no model call, and
    keeps the chain coherent where one candidate, or ten neither pruned nor ranked, mostly do not."""
    chain = ToyChain(10)
    trials, b = 40, 10
    # replacement: the chain's held ends would otherwise be guided (model calls of their own)
    free = dict(prune_score="disagreement", harmonize_tolerance=None, harmonize_from=1.0, held_positions="replace")
    configs = {
        "one": CDGSConfig(method="sequential", num_candidates=1),
        "unranked": CDGSConfig(num_candidates=b, elite_fraction=1.0, final_scoring="never", **free),
        "free": CDGSConfig(num_candidates=b, **free),
    }
    rates, phases = {}, {}
    for name, cfg in configs.items():
        x = torch.randn(trials * cfg.population, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        res, _ = _search(
            lambda s: chain.denoiser(s.alphas_cumprod),
            x,
            DDIMScheduler,
            cfg,
            1,
            {1: plan_windows(10, 2, 1)},
            steps=4,
            eta=1.0,
            quiet=quiet,
            anchors=chain.anchors(),
            scheduler_config={"beta_schedule": "squaredcos_cap_v2"},
        )
        rates[name] = chain.success(res.latents).float().mean().item()
        phases[name] = set(res.stats.by_phase)
    assert phases["free"] == {"sample"}  # no prune, score or final-ranking evaluation
    assert rates["one"] < 0.5 and rates["unranked"] < 0.5 and rates["free"] > 0.9, rates


def test_the_free_sequential_score_refuses_a_best_first_pass():
    """Best-first rendering compares a candidate's score before and after the pass; the pass has no held positions to
    disagree with, so the free sequential score asks for the winner alone (or a ranking by inversion)."""
    with pytest.raises(ValueError, match="`harmonize_tolerance`=2.0 .* harmonize_tolerance=None"):
        CDGSConfig(prune_score="disagreement")
    assert not CDGSConfig(prune_score="disagreement", harmonize_tolerance=None).renders_best_first
    CDGSConfig(prune_score="disagreement", rank_by="inversion")  # ranked again by inversion: allowed
    CDGSConfig(method="multidiffusion", prune_score="disagreement")  # the parallel compositions' own free score


def test_a_window_that_would_end_flush_against_fixed_positions_moves_to_bridge_to_them():
    from cdgs_gen.sequential import bridge_shift

    def shift(length, window, stride, fixed_positions, m, circular=False, plans=None):
        comp = WindowCompositor(plans or {1: plan_windows(length, window, stride, circular=circular)})
        shape = (1, length) if plans is None else (1, 4, length)
        fixed = torch.zeros(*shape, dtype=torch.bool)
        fixed[..., list(fixed_positions)] = True
        return bridge_shift(comp, fixed, m)

    first, second = range(0, 16), range(48, 64)
    # windows of 16 at stride 8 over 64, grown from the left photo: [32, 48) holds [32, 40) and ends flush at 48
    assert shift(64, 16, 8, [*first, *range(16, 40), *second], 4) == 4  # -> [36, 52): 4 on each side
    assert shift(64, 16, 8, [*first, *range(16, 32), *range(40, 48), *second], 3) == 4  # [24, 40): flush at 40
    assert shift(64, 16, 8, [*range(0, 28), *range(36, 64)], 3) == 0  # free in the middle: it bridges already
    assert shift(64, 16, 8, [*first, *range(16, 32)], 3) == 0  # nothing fixed beyond its edge: no move
    assert shift(64, 16, 8, [*first, *range(24, 64)], 2) == -4  # flush against the left photo: moves left
    assert shift(64, 16, 8, [*range(24, 64)], 2) == 0  # its left edge free with nothing beyond: no move
    assert shift(64, 16, 8, [*range(0, 56)], 6, circular=True) == 4  # flush against the start across a 360 wrap
    assert shift(64, 16, 8, [*range(0, 56)], 6) == 0  # the panorama's end: nothing beyond
    assert shift(13, 4, 2, [0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12], 3) == 0  # one fixed position: nothing to halve
    assert shift(64, 16, 8, [*first, *range(16, 40), *range(48, 52)], 4) == 4  # at most the run beyond: 4
    assert shift(64, 16, 8, [*first, *range(16, 40), 48], 4) == 1
    grid = {2: plan_windows(4, 4, 4), 3: plan_windows(64, 16, 8)}  # a grid of windows: left as it is
    assert shift(64, 16, 8, [*first, *range(16, 40), *second], 4, plans=grid) == 0
