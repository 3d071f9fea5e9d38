import pytest
import torch

from cdgs_gen import plan_windows


@pytest.mark.parametrize(
    "length,window,stride", [(20, 8, 3), (72, 64, 8), (64, 64, 8), (10, 4, 4), (11, 4, 4), (9, 2, 1)]
)
def test_plan_covers_every_index_and_last_window_is_flush(length, window, stride):
    plan = plan_windows(length, window, stride)
    assert plan.starts[0] == 0
    assert plan.starts[-1] + window == length
    assert (plan.coverage() >= 1).all()
    assert all(b - a <= stride for a, b in zip(plan.starts, plan.starts[1:]))
    assert plan.index.shape == (plan.num_windows, window)


def test_plan_matches_multidiffusion_view_count():
    # 512x4608 image -> latent width 576, window 64, stride 8: MultiDiffusion's 65 views (72 circular).
    assert plan_windows(576, 64, 8).num_windows == 65
    assert plan_windows(576, 64, 8, circular=True).num_windows == 72


def test_circular_plan_wraps_and_covers_evenly():
    plan = plan_windows(20, 8, 4, circular=True)
    assert plan.starts == (0, 4, 8, 12, 16)
    assert plan.index[-1].tolist() == [16, 17, 18, 19, 0, 1, 2, 3]
    assert torch.equal(plan.coverage(), torch.full((20,), 2.0, dtype=torch.float64))


def test_feathered_weights_are_positive_and_peak_in_the_middle():
    w = plan_windows(16, 8, 4).weights("feathered")
    assert (w > 0).all()
    assert w.tolist() == [1, 2, 3, 4, 4, 3, 2, 1]


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(length=10, window=12, stride=2), "window"),
        (dict(length=10, window=4, stride=0), "stride"),
        (dict(length=10, window=4, stride=-1), "stride"),
        (dict(length=10, window=4, stride=5), "gaps|no window covers"),
        (dict(length=0, window=4, stride=1), "length"),
        (dict(length=10, window=4.0, stride=1), "window"),
    ],
)
def test_plan_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        plan_windows(**kwargs)


def test_unknown_blend_is_rejected():
    with pytest.raises(ValueError, match="blend"):
        plan_windows(10, 4, 2).weights("gaussian")


def test_moved_overlap_moves_every_interior_window_and_still_covers_every_position():
    from cdgs_gen.windows import moved_overlap

    moved = moved_overlap(64, 16, 4, 3)
    assert moved.starts == (0, 3, 7, 11, 15, 19, 23, 27, 31, 35, 39, 43, 47, 48)  # flush windows at both ends
    assert bool((moved.coverage() >= 1).all())
    assert moved_overlap(64, 16, 4, 0) == plan_windows(64, 16, 4)
    ring = moved_overlap(64, 16, 8, 5, circular=True)
    assert ring.starts == tuple(range(5, 64, 8)) and bool((ring.coverage() == 2).all())
    for bad in (4, -1, 1.5, True):
        with pytest.raises(ValueError, match="shift"):
            moved_overlap(64, 16, 4, bad)
