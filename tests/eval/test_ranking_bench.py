"""The ranking benchmark judges both aggregations on the candidates the search really ranked: recording the final
ranking changes nothing, and the pick of the config's own aggregation is the sample the search returned."""

import torch
from diffusers import DDIMScheduler

from cdgs_gen import CDGSConfig, ResamplingScheduler, WindowCompositor, guided_search, plan_windows
from cdgs_gen.eval.benchmarks.ranking_bench import final_scores_recorded, picks
from cdgs_gen.toy import ToyChain


def _run(config, record: bool):
    chain = ToyChain(6)
    scheduler = DDIMScheduler(beta_schedule="squaredcos_cap_v2")
    scheduler.set_timesteps(12)
    comp = WindowCompositor({1: plan_windows(6, 2, 1)})
    gen = torch.Generator().manual_seed(5)
    latents = torch.randn(2 * config.population, 6, dtype=torch.float64, generator=gen)
    model = chain.denoiser(scheduler.alphas_cumprod)
    if not record:
        return guided_search(model, latents, ResamplingScheduler(scheduler), comp, config, generator=gen), None
    with final_scores_recorded() as recorded:
        result = guided_search(model, latents, ResamplingScheduler(scheduler), comp, config, generator=gen)
    return result, recorded


def test_recording_the_final_ranking_changes_nothing_and_the_own_pick_is_the_output():
    for aggregation in ("sum", "max"):
        config = CDGSConfig.full_search(num_candidates=4, score_aggregation=aggregation)
        plain, _ = _run(config, record=False)
        result, recorded = _run(config, record=True)
        assert torch.equal(plain.latents, result.latents)
        assert len(recorded) == 1
        clean, window_scores = recorded[0]
        assert clean.shape == (8, 6) and window_scores.shape == (8, 5)
        assert torch.equal(picks(clean, window_scores, 4, aggregation), result.latents)


def test_the_candidates_report_records_every_prune_without_changing_the_search():
    """``candidates_bench`` reads the sequential prunes' newest-window curvature: one `(N,)` record per prune (every
    window but the last), the search's output unchanged, the original scoring put back afterwards."""
    import cdgs_gen.sequential as sequential
    from cdgs_gen.eval.benchmarks.candidates_bench import prune_scores_recorded

    config = CDGSConfig.full_search(num_candidates=4)
    plain, _ = _run(config, record=False)
    original = sequential.curvature
    with prune_scores_recorded() as prunes:
        recorded, _ = _run(config, record=False)
    assert sequential.curvature is original
    assert torch.equal(plain.latents, recorded.latents)
    assert len(prunes) == 5 - 1 and all(g.shape == (8,) and bool((g > 0).all()) for g in prunes)
