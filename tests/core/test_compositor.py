import logging

import pytest
import torch

from cdgs_gen import WindowCompositor, plan_windows


def test_split_then_merge_is_identity_on_two_axes():
    comp = WindowCompositor({3: plan_windows(20, 8, 3), 2: plan_windows(10, 4, 2)}, blend="feathered")
    x = torch.randn(2, 3, 10, 20, dtype=torch.float64)
    windows = comp.split(x)
    assert windows.shape == (2 * comp.num_windows, 3, 4, 8)
    assert torch.allclose(comp.merge(windows, 2), x, atol=1e-12)


def test_split_rows_hold_the_window_they_name():
    comp = WindowCompositor({3: plan_windows(20, 8, 3), 2: plan_windows(10, 4, 2)})
    x = torch.randn(2, 3, 10, 20)
    windows, rows = comp.split(x), comp.rows(2)
    for r in range(len(rows)):
        b, (h0, w0) = rows.sample_index[r].item(), rows.starts[r].tolist()
        assert torch.equal(windows[r], x[b, :, h0 : h0 + 4, w0 : w0 + 8])


def test_merge_is_the_coverage_weighted_average():
    # windows [0..3] and [2..5] over length 6: positions 2, 3 average the two windows' values.
    comp = WindowCompositor({1: plan_windows(6, 4, 2)})
    values = torch.tensor([[1.0, 1, 1, 1], [3.0, 3, 3, 3]])
    merged = comp.merge(values, 1)
    assert merged.tolist() == [[1.0, 1.0, 2.0, 2.0, 3.0, 3.0]]


def test_circular_merge_wraps_the_seam():
    comp = WindowCompositor({1: plan_windows(6, 4, 3, circular=True)})
    # windows: [0,1,2,3] and [3,4,5,0]; position 0 and 3 are shared.
    values = torch.tensor([[0.0, 0, 0, 0], [4.0, 4, 4, 4]])
    assert comp.merge(values, 1).tolist() == [[2.0, 0.0, 0.0, 2.0, 4.0, 4.0]]


def test_all_windows_and_candidates_go_through_in_budgeted_calls():
    comp = WindowCompositor({1: plan_windows(40, 8, 2)}, max_batch=25)  # 17 windows
    calls = []

    def predict(windows, t, rows):
        calls.append(windows.shape[0])
        return windows * 2

    x = torch.randn(3, 40)
    out = comp(predict, x, torch.tensor(10))
    assert calls == [25, 25, 1]  # 51 rows in ceil(51 / 25) calls, never one per window
    assert torch.allclose(out, 2 * x)
    assert comp.stats.window_evals == 51 and comp.stats.model_calls == 3


def test_out_of_memory_halves_the_batch_and_warns_once(caplog):
    comp = WindowCompositor({1: plan_windows(40, 8, 2)})
    seen = []

    def predict(windows, t, rows):
        seen.append(windows.shape[0])
        if windows.shape[0] > 10:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return windows + 1

    x = torch.randn(2, 40)
    with caplog.at_level(logging.WARNING):
        out = comp(predict, x, torch.tensor(1))
        comp(predict, x, torch.tensor(1))
    assert torch.allclose(out, x + 1)
    assert comp.max_batch == 8
    assert seen[:3] == [34, 17, 8]
    assert sum("Out of memory" in r.message for r in caplog.records) == 1


def test_other_errors_are_not_swallowed():
    comp = WindowCompositor({1: plan_windows(10, 4, 2)})

    def predict(windows, t, rows):
        raise RuntimeError("shape mismatch")

    with pytest.raises(RuntimeError, match="shape mismatch"):
        comp(predict, torch.randn(1, 10), torch.tensor(0))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(plans={}), "at least one axis"),
        (dict(plans={0: plan_windows(10, 4, 2)}), "axes"),
        (dict(plans={1: plan_windows(10, 4, 2)}, blend="box"), "blend"),
        (dict(plans={1: plan_windows(10, 4, 2)}, max_batch=0), "max_batch"),
    ],
)
def test_compositor_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        WindowCompositor(**kwargs)


def test_latent_that_does_not_match_the_plan_is_rejected():
    comp = WindowCompositor({1: plan_windows(10, 4, 2)})
    with pytest.raises(ValueError, match="do not match"):
        comp.split(torch.randn(1, 12))


def test_per_window_weights_replace_the_blend_on_their_axis():
    # windows [0..3] and [2..5]; the second window's first position gets weight 0.25
    weights = torch.ones(2, 4, dtype=torch.float64)
    weights[1, 0] = 0.25
    comp = WindowCompositor({1: plan_windows(6, 4, 2)}, window_weights={1: weights})
    values = torch.tensor([[1.0, 1, 1, 1], [3.0, 3, 3, 3]], dtype=torch.float64)
    merged = comp.merge(values, 1)
    assert merged[0, 2].item() == pytest.approx((1 * 1 + 3 * 0.25) / 1.25)
    assert merged[0, 3].item() == pytest.approx(2.0)
    x = torch.randn(3, 6, dtype=torch.float64)
    assert torch.allclose(comp.merge(comp.split(x), 3), x)  # still an exact inverse of split


def test_per_window_weights_are_validated():
    with pytest.raises(ValueError, match="window_weights"):
        WindowCompositor({1: plan_windows(6, 4, 2)}, window_weights={1: torch.ones(3, 4)})
    with pytest.raises(ValueError, match="window_weights"):
        WindowCompositor({1: plan_windows(6, 4, 2)}, window_weights={1: torch.zeros(2, 4)})
    with pytest.raises(ValueError, match="no plan"):
        WindowCompositor({1: plan_windows(6, 4, 2)}, window_weights={2: torch.ones(2, 4)})
