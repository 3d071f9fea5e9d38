"""The default on a short schedule (cdgs_gen.few_steps): the one-level score (the noise estimate on the clean
window), the config the pipelines run below 24 steps, and what the one-level score finds on the toy chain."""

import pytest
import torch
from diffusers import DDIMScheduler
from helpers import make_scheduler

from cdgs_gen import CDGSConfig, ResamplingScheduler, SearchHooks, WindowCompositor, guided_search, plan_windows
from cdgs_gen.few_steps import at_steps
from cdgs_gen.pruning import inversion_curvature
from cdgs_gen.toy import ToyChain


def test_one_inversion_level_scores_the_norm_of_the_noise_estimate_on_the_clean_window():
    """One level: the path's one leg from the clean end, where the noise is zero, so g = ||eps_theta(x0, tau_1)||
    (Eq. 4 with eps_0 = 0); the model sees the clean window itself, scaled as a sample at that level."""
    windows = torch.tensor([[3.0, 4.0], [0.0, 1.0]], dtype=torch.float64)
    seen = []

    def evaluate(x, t, rows):  # an epsilon model that returns twice its input
        seen.append((x.clone(), t))
        return 2 * x

    g = inversion_curvature(evaluate, windows, None, [0.64], [7], prediction_type="epsilon")
    assert len(seen) == 1 and seen[0][1] == 7
    torch.testing.assert_close(seen[0][0], windows)  # epsilon models take the VP sample as it is
    torch.testing.assert_close(g, torch.tensor([10.0, 2.0]))  # ||2 x0||
    with pytest.raises(ValueError, match="at least 1 level"):
        inversion_curvature(evaluate, windows, None, [], [], prediction_type="epsilon")
    assert CDGSConfig(inversion_steps=1).num_inversion_steps(50) == 1
    with pytest.raises(ValueError, match=r"`inversion_steps` must be 'auto', None or an int >= 1, got 0"):
        CDGSConfig(inversion_steps=0)


def test_below_24_steps_the_default_scores_with_one_level_and_renders_the_winner_once_within_3x():
    at4, at9 = (at_steps(CDGSConfig(), n) for n in (4, 9))
    assert at_steps(CDGSConfig(), 3) == CDGSConfig()  # below 4 steps: as it was
    for few in (at4, at9):
        assert few.num_inversion_steps(4) == 1 and few.harmonize_tolerance is None
        assert (few.moving_windows, few.num_elites) == (False, 2)
    # the pass is one step at 4 (from level 3), two at 9 (from level 7): 3 candidates and U = 1 where it is one step
    assert (at4.population, at4.harmonize_resample, at9.population, at9.harmonize_resample) == (3, 1, 4, 2)
    # what the caller set is kept; inversion_steps set (4: the previous default's) keeps the whole config
    previous = CDGSConfig(inversion_steps=4)
    assert at_steps(previous, 4) is previous
    assert at_steps(CDGSConfig(num_candidates=4), 4).population == 4
    assert at_steps(CDGSConfig(harmonize_tolerance=1.5), 4).harmonize_tolerance == 1.5
    kept = at_steps(CDGSConfig(harmonize_resample=3), 4)
    assert (kept.harmonize_resample, kept.moving_windows) == (3, None)
    for other in (CDGSConfig(method="multidiffusion"), CDGSConfig.paper_panorama(), CDGSConfig(harmonize_from=1.0)):
        assert at_steps(other, 4) is other and at_steps(other, 50) is other


def test_from_24_steps_the_default_changes_only_its_score_to_one_level_and_renders_the_winner_alone():
    """Stop 52: at 24-50 steps the default keeps its population, elites, moving grid and pass, and scores each window
    with one model call (was three levels: 3 calls per candidate and window), the winner rendered alone."""
    for steps in (24, 28, 30, 40, 50):
        long = at_steps(CDGSConfig(), steps)
        assert long == CDGSConfig(inversion_steps=1, harmonize_tolerance=None)
        assert long.num_inversion_steps(steps) == 1 and CDGSConfig().num_inversion_steps(steps) == 3
    # stop 51's default from 24 steps: the three levels set by the caller, its tolerance kept
    stop51 = CDGSConfig(inversion_steps=3)
    assert at_steps(stop51, 50) is stop51 and stop51.harmonize_tolerance == 2.0
    assert at_steps(CDGSConfig(harmonize_tolerance=1.5), 50).harmonize_tolerance == 1.5
    assert at_steps(CDGSConfig(num_candidates=6), 50).population == 6


def test_the_one_level_score_prunes_the_toy_chain_at_4_steps(quiet):
    """On the toy chain at 4 steps (10 signs, windows of 2 at stride 1, each holding its left neighbour), pruning and
    ranking by the one-level score keeps the chain coherent where one candidate, or ten neither pruned nor ranked,
    mostly do not; it costs one evaluation per candidate and finished window."""
    chain = ToyChain(10)
    trials, b = 40, 10
    plain = dict(harmonize_tolerance=None, harmonize_from=1.0, held_positions="replace")  # no pass, no guidance
    configs = {
        "one": CDGSConfig(method="sequential", num_candidates=1),
        "unranked": CDGSConfig(num_candidates=b, elite_fraction=1.0, final_scoring="never", **plain),
        "one level": CDGSConfig(num_candidates=b, inversion_steps=1, **plain),
    }
    rates, scored = {}, {}
    for name, cfg in configs.items():
        scheduler = make_scheduler(DDIMScheduler, steps=4, beta_schedule="squaredcos_cap_v2")
        x = torch.randn(trials * cfg.population, 10, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        result = guided_search(
            chain.denoiser(scheduler.alphas_cumprod),
            x,
            ResamplingScheduler(scheduler),
            WindowCompositor({1: plan_windows(10, 2, 1)}),
            cfg.replace(eta=1.0),
            generator=torch.Generator().manual_seed(1),
            anchors=chain.anchors(),
            hooks=SearchHooks(progress_bar=quiet),
        )
        rates[name] = chain.success(result.latents).float().mean().item()
        scored[name] = result.stats.by_phase.get("prune", 0) + result.stats.by_phase.get("final", 0)
    assert rates["one"] < 0.5 and rates["unranked"] < 0.5 and rates["one level"] > 0.9, rates
    # the chain grows from both held ends, so 8 of its 9 windows are generated (the last holds only finished
    # positions); each is scored by one evaluation per candidate
    assert scored["one level"] == trials * b * 8
