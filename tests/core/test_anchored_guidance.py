"""``held_positions="anchored"``: reconstruction guidance in the windows that hold a user's anchor, replacement in
the others, checked on a Gaussian chain whose conditional law is known in closed form."""

import math

import pytest
import torch
from diffusers import DDIMScheduler

from cdgs_gen import Anchors, CDGSConfig, WindowCompositor, guided_search, plan_windows
from cdgs_gen.cost import planned_cost
from cdgs_gen.resampling import ResamplingScheduler

LENGTH, WINDOW, STRIDE, RHO, HELD = 12, 4, 2, 0.98, 2.0
STEPS, ROWS = 20, 256


def _scheduler():
    sched = DDIMScheduler(
        beta_schedule="scaled_linear", beta_start=0.00085, beta_end=0.012, clip_sample=False, set_alpha_to_one=True
    )
    sched.set_timesteps(STEPS)
    return sched


def _exact_eps(sched):
    """The exact epsilon of a window of a stationary AR(1) chain, x ~ N(0, S) with S_jk = rho^|j - k|."""
    index = torch.arange(WINDOW, dtype=torch.float64)
    cov = RHO ** (index[:, None] - index[None]).abs()
    alphas = sched.alphas_cumprod.double()

    def predict(windows, t, rows):
        abar = float(alphas[int(t)])
        noisy = abar * cov + (1 - abar) * torch.eye(WINDOW, dtype=torch.float64)
        x = windows.double().reshape(windows.shape[0], WINDOW)
        return ((1 - abar) ** 0.5 * x @ torch.linalg.inv(noisy).T).reshape(windows.shape).to(windows.dtype)

    return predict


def _first_position_held():
    mask = torch.zeros(1, LENGTH, dtype=torch.bool)
    mask[0, 0] = True
    values = torch.zeros(1, LENGTH, dtype=torch.float64)
    values[0, 0] = HELD
    return Anchors(mask, values)


def _run(config, anchors, rows=ROWS):
    sched = _scheduler()
    compositor = WindowCompositor({1: plan_windows(LENGTH, WINDOW, STRIDE)})
    latents = torch.randn(rows, LENGTH, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    result = guided_search(
        _exact_eps(sched),
        latents,
        ResamplingScheduler(sched),
        compositor,
        config,
        generator=torch.Generator().manual_seed(2),
        anchors=anchors,
    )
    return result, compositor


def test_guiding_the_anchored_window_brings_the_next_position_to_its_conditional_law():
    """Given x_0 = h the next position is N(rho h, 1 - rho^2): mean 1.96, mean squared step (1 - rho)^2 h^2 +
    1 - rho^2 = 0.0412. Replacement leaves it near the unconditional draw; guidance at w_r = 4 reaches the law."""
    sequential = CDGSConfig(method="sequential", num_candidates=1, harmonize_from=1.0)
    expected_mean, expected_step = RHO * HELD, (1 - RHO) ** 2 * HELD**2 + 1 - RHO**2
    for held_positions, weight in (("replace", 1.0), ("anchored", 1.0), ("anchored", 4.0)):
        config = sequential.replace(held_positions=held_positions, reconstruction_weight=weight)
        x = _run(config, _first_position_held())[0].latents
        mean, step = float(x[:, 1].mean()), float(((x[:, 1] - x[:, 0]) ** 2).mean())
        if held_positions == "replace":
            assert abs(mean - expected_mean) > 0.8 and step > 10 * expected_step
        elif weight == 1.0:  # part of the way (Ho et al.'s w_r = 1)
            assert 0.2 < expected_mean - mean < 0.9 and expected_step < step < 0.5 * 1.47
        else:
            assert abs(mean - expected_mean) < 0.2 and 0.5 * expected_step < step < 1.5 * expected_step
        assert torch.all(x[:, 0] == HELD)


def test_only_the_windows_that_hold_an_anchor_are_guided_and_without_one_it_is_replacement():
    sequential = CDGSConfig(method="sequential", num_candidates=1, harmonize_from=1.0, held_positions="anchored")
    result, _ = _run(sequential, _first_position_held(), rows=8)
    # one window of five holds position 0: a backward pass (two evaluations) per row and level there only
    assert result.stats.by_phase == {"sample": 8 * 5 * STEPS, "guidance": 2 * 8 * STEPS}
    everywhere, _ = _run(sequential.replace(held_positions="reconstruction"), _first_position_held(), rows=8)
    assert everywhere.stats.by_phase["guidance"] == 2 * 8 * 5 * STEPS  # every later window holds its neighbour
    plain, _ = _run(sequential.replace(held_positions="replace"), None, rows=8)
    unanchored, _ = _run(sequential, None, rows=8)
    assert torch.equal(plain.latents, unanchored.latents) and "guidance" not in unanchored.stats.by_phase


def test_the_default_guides_anchored_windows_and_the_planned_price_counts_it():
    config = CDGSConfig.video(harmonize_tolerance=math.inf)  # no re-render: the plan's count is the run's
    assert (config.held_positions, config.reconstruction_weight) == ("anchored", 4.0)
    assert CDGSConfig.panorama() == CDGSConfig().validated() == CDGSConfig.video()
    anchors = _first_position_held()
    result, compositor = _run(config, anchors, rows=config.population)
    planned = planned_cost(_scheduler(), compositor, config, (LENGTH,), anchors)
    assert planned.by_phase == dict(result.stats.by_phase) and planned.by_phase["guidance"] > 0
    assert "guidance" not in planned_cost(_scheduler(), compositor, config, (LENGTH,)).by_phase


def test_checkpointed_turns_gradient_checkpointing_on_for_the_call_and_back():
    from diffusers import UNet2DModel

    from cdgs_gen.pipelines.conditioning import checkpointed

    torch.manual_seed(0)
    model = UNet2DModel(
        sample_size=8, in_channels=2, out_channels=2, block_out_channels=(8, 8), layers_per_block=1,
        down_block_types=("DownBlock2D", "DownBlock2D"), up_block_types=("UpBlock2D", "UpBlock2D"),
        norm_num_groups=4,
    ).eval().requires_grad_(False)  # fmt: skip
    x = torch.randn(1, 2, 8, 8)

    def grad_of_input():
        with torch.enable_grad():
            z = x.clone().requires_grad_(True)
            (g,) = torch.autograd.grad(model(z, 10).sample.square().sum(), z)
        return g

    plain = grad_of_input()
    with checkpointed(model):
        assert model.is_gradient_checkpointing
        assert torch.allclose(grad_of_input(), plain, atol=1e-6)
    assert not model.is_gradient_checkpointing
    model.enable_gradient_checkpointing()  # a caller's own setting stays
    with checkpointed(model):
        pass
    assert model.is_gradient_checkpointing
    with checkpointed(torch.nn.Linear(2, 2)):  # no checkpointing support: called as it is
        pass
    with pytest.raises(RuntimeError), checkpointed(model):
        raise RuntimeError("the call failed")
    assert model.is_gradient_checkpointing


def test_the_video_default_search_and_pass_keep_the_conditional_law():
    """The whole default (the short search, then the harmonisation pass from 0.8) with one candidate: the pass guides
    the anchored window too, so the frame after the held one keeps its conditional law; replacement loses it."""
    expected_mean, expected_step = RHO * HELD, (1 - RHO) ** 2 * HELD**2 + 1 - RHO**2
    for held_positions in ("replace", "anchored"):
        config = CDGSConfig.video(held_positions=held_positions, num_candidates=1)
        x = _run(config, _first_position_held())[0].latents
        mean, step = float(x[:, 1].mean()), float(((x[:, 1] - x[:, 0]) ** 2).mean())
        if held_positions == "replace":
            assert abs(mean - expected_mean) > 0.8 and step > 10 * expected_step
        else:
            assert abs(mean - expected_mean) < 0.25 and step < 2 * expected_step


def test_guided_compose_guides_exactly_the_windows_that_hold_an_anchor():
    from cdgs_gen.reconstruction import guided_compose, guided_model_output

    sched = _scheduler()
    scheduler = ResamplingScheduler(sched)
    predict = _exact_eps(sched)
    compositor = WindowCompositor({1: plan_windows(LENGTH, WINDOW, STRIDE)})
    x = torch.randn(3, LENGTH, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    i = 12
    t = scheduler.timesteps[i]
    nothing = Anchors(torch.zeros(1, LENGTH, dtype=torch.bool), torch.zeros(1, LENGTH, dtype=torch.float64))
    out, windows = guided_compose(compositor, predict, x, t, i, nothing, scheduler, 4.0)
    plain, plain_windows = compositor.compose(predict, x, t)
    assert torch.equal(out, plain) and torch.equal(windows, plain_windows)
    held = _first_position_held()
    out, windows = guided_compose(compositor, predict, x, t, i, held, scheduler, 4.0)
    m = compositor.num_windows
    first = torch.arange(3) * m  # window 0 of each row: the only one holding position 0
    rest = torch.tensor([r for r in range(3 * m) if r % m])
    assert torch.equal(windows[rest], plain_windows[rest])
    split = compositor.split
    anchors = Anchors(split(held.mask.expand(3, -1))[first], split(held.values.expand(3, -1))[first])
    rows = compositor.rows(3).select(first)
    expected = guided_model_output(predict, split(x)[first], i, t, rows, anchors, scheduler, compositor, 4.0)
    assert torch.allclose(windows[first], expected, atol=1e-12)
    assert not torch.allclose(windows[first], plain_windows[first])
    assert torch.allclose(out, compositor.merge(windows, 3))
    assert compositor.stats.by_phase["guidance"] == 2 * 2 * 3  # two guided calls of three rows each
