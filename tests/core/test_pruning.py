import pytest
import torch
from diffusers import DDIMScheduler

from cdgs_gen import WindowRows, aggregate_scores, inversion_curvature, refill_counts, refill_index
from cdgs_gen.pruning import distinct_elites
from cdgs_gen.toy import GaussianMixtureDenoiser

SEGMENTS = [(-1.0, -0.5), (-0.1, 0.2), (0.6, 1.0)]


def _rows(n):
    zeros = torch.zeros(n, dtype=torch.long)
    return WindowRows(zeros, zeros, zeros[:, None])


def test_curvature_ranks_in_distribution_below_out_of_distribution():
    """The paper's 1-D OOD check: data on three segments, curvature over the first 20% of a 100-step inversion."""
    scheduler = DDIMScheduler(clip_sample=False)
    scheduler.set_timesteps(100)
    data = torch.cat([torch.linspace(a, b, 200) for a, b in SEGMENTS])[:, None]
    model = GaussianMixtureDenoiser.from_samples(data, 0.02, scheduler.alphas_cumprod)
    x = torch.linspace(-1, 1, 161, dtype=torch.float64)[:, None]
    steps = scheduler.timesteps.flip(0)[:20]
    abars = [float(scheduler.alphas_cumprod[t]) for t in steps]
    g = inversion_curvature(model, x, _rows(len(x)), abars, list(steps))
    v = x[:, 0]
    inside = torch.zeros_like(v, dtype=torch.bool)
    far_outside = torch.ones_like(v, dtype=torch.bool)
    for a, b in SEGMENTS:
        inside |= (v >= a) & (v <= b)
        far_outside &= (v < a - 0.05) | (v > b + 0.05)
    assert g[inside].max() < g[far_outside].min()
    assert g[far_outside].median() > 3 * g[inside].median()


def test_curvature_of_a_straight_path_is_zero():
    # A model whose eps does not depend on the point or the level gives a straight inversion path.
    const = torch.randn(1, 3)
    g = inversion_curvature(
        lambda w, t, r: const.expand_as(w), torch.randn(4, 3), _rows(4), [0.9, 0.7, 0.5, 0.3], [1, 2, 3, 4]
    )
    assert torch.allclose(g, torch.zeros(4), atol=1e-6)


def test_curvature_sums_successive_eps_differences():
    calls = iter([torch.zeros(2, 2), torch.ones(2, 2), torch.zeros(2, 2)])
    g = inversion_curvature(lambda w, t, r: next(calls), torch.zeros(2, 2), _rows(2), [0.9, 0.5, 0.1], [1, 2, 3])
    assert torch.allclose(g, torch.full((2,), 2 * 2**0.5))  # ||1-0|| + ||0-1||, L2 over each window's 2 values


def test_inversion_needs_a_level_with_a_timestep():
    with pytest.raises(ValueError, match="at least 1 level"):
        inversion_curvature(lambda w, t, r: w, torch.zeros(1, 1), _rows(1), [], [])
    with pytest.raises(ValueError, match="2 levels and 1 timesteps"):
        inversion_curvature(lambda w, t, r: w, torch.zeros(1, 1), _rows(1), [0.5, 0.4], [1])


@pytest.mark.parametrize(
    "b,k,expected", [(10, 4, [3, 3, 2, 2]), (10, 3, [4, 3, 3]), (8, 4, [2, 2, 2, 2]), (5, 1, [5]), (7, 7, [1] * 7)]
)
def test_elites_refill_evenly_best_first(b, k, expected):
    assert refill_counts(b, k) == expected
    assert sum(expected) == b and max(expected) - min(expected) <= 1


def test_select_and_refill_per_group():
    scores = torch.tensor([[5.0, 1.0, 3.0, 2.0, 9.0], [0.0, 4.0, 4.0, 1.0, 2.0]])
    distinct = torch.arange(10.0)  # every candidate different: the K best by score
    elites = distinct_elites(scores, distinct, 2)
    assert elites.tolist() == [[1, 3], [0, 3]]
    assert refill_index(elites, 5).tolist() == [1, 1, 1, 3, 3, 5, 5, 5, 8, 8]


def test_sum_and_mean_rank_alike_max_targets_the_worst_window():
    g = torch.tensor([[1.0, 1.0, 1.0, 1.0], [0.1, 0.1, 0.1, 3.0]])
    assert aggregate_scores(g, "sum").argmin() == aggregate_scores(g, "mean").argmin() == 1
    assert aggregate_scores(g, "max").argmin() == 0
    with pytest.raises(ValueError, match="score_aggregation"):
        aggregate_scores(g, "median")
