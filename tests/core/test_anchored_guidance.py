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
        config = config.replace(reconstruction_schedule="constant")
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
    # one window of five holds position 0: one more forward pass per row and level there only
    assert result.stats.by_phase == {"sample": 8 * 5 * STEPS, "guidance": 8 * STEPS}
    backward, _ = _run(sequential.replace(reconstruction_gradient="backward"), _first_position_held(), rows=8)
    assert backward.stats.by_phase == {"sample": 8 * 5 * STEPS, "guidance": 2 * 8 * STEPS}  # a backward pass: two
    assert torch.allclose(backward.latents, result.latents, atol=1e-6)  # the exact score's Jacobian is symmetric
    everywhere, _ = _run(sequential.replace(held_positions="reconstruction"), _first_position_held(), rows=8)
    assert everywhere.stats.by_phase["guidance"] == 8 * 5 * STEPS  # every later window holds its neighbour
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
    the anchored window too, so the frame after the held one keeps its conditional law; replacement loses it. Both
    weight schedules keep it, for the same evaluations (the rising weight costs no model call)."""
    expected_mean, expected_step = RHO * HELD, (1 - RHO) ** 2 * HELD**2 + 1 - RHO**2
    counts = set()
    for held_positions, schedule in (("replace", "rising"), ("anchored", "constant"), ("anchored", "rising")):
        config = CDGSConfig.video(held_positions=held_positions, num_candidates=1, reconstruction_schedule=schedule)
        result = _run(config, _first_position_held())[0]
        x = result.latents
        mean, step = float(x[:, 1].mean()), float(((x[:, 1] - x[:, 0]) ** 2).mean())
        if held_positions == "replace":
            assert abs(mean - expected_mean) > 0.8 and step > 10 * expected_step
        else:
            assert abs(mean - expected_mean) < 0.25 and step < 2 * expected_step
            counts.add(tuple(sorted(result.stats.by_phase.items())))
    assert len(counts) == 1


def test_the_rising_weight_conditions_harder_at_high_noise_where_the_anchor_is_small():
    """An anchor of small scale (v = 0.01: the weight at its cap, 4 w_r, wherever abar < 0.97) pulls the next position
    nearer its conditional mean at w_r = 1 than the constant w_r = 1 does; an anchor of unit scale barely moves."""
    sequential = CDGSConfig(method="sequential", num_candidates=1, harmonize_from=1.0, reconstruction_weight=1.0)
    small = _first_position_held()
    small.values[0, 0] = 0.1
    means = {}
    for schedule in ("constant", "rising"):
        x = _run(sequential.replace(reconstruction_schedule=schedule), small)[0].latents
        means[schedule] = float(x[:, 1].mean())
    assert abs(means["rising"] - RHO * 0.1) < 0.5 * abs(means["constant"] - RHO * 0.1)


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
    config = CDGSConfig()
    out, windows = guided_compose(compositor, predict, x, t, i, nothing, scheduler, config)
    plain, plain_windows = compositor.compose(predict, x, t)
    assert torch.equal(out, plain) and torch.equal(windows, plain_windows)
    held = _first_position_held()
    out, windows = guided_compose(compositor, predict, x, t, i, held, scheduler, config)
    m = compositor.num_windows
    first = torch.arange(3) * m  # window 0 of each row: the only one holding position 0
    rest = torch.tensor([r for r in range(3 * m) if r % m])
    assert torch.equal(windows[rest], plain_windows[rest])
    split = compositor.split
    anchors = Anchors(split(held.mask.expand(3, -1))[first], split(held.values.expand(3, -1))[first])
    rows = compositor.rows(3).select(first)
    expected = guided_model_output(
        predict, split(x)[first], i, t, rows, anchors, scheduler, compositor, 4.0, schedule="adaptive"
    )
    assert torch.allclose(windows[first], expected, atol=1e-12)
    assert not torch.allclose(windows[first], plain_windows[first])
    assert torch.allclose(out, compositor.merge(windows, 3))
    assert compositor.stats.by_phase["guidance"] == 2 * 3  # two guided calls of three rows, one more pass each


def _guided(predict, x, gradient, i=12):
    """The guided output of LENGTH-long single windows ``x`` with position 0 held at HELD, and the plain one."""
    from cdgs_gen.reconstruction import guided_model_output

    scheduler = ResamplingScheduler(_scheduler())
    compositor = WindowCompositor({1: plan_windows(WINDOW, WINDOW, STRIDE)})
    mask = torch.zeros_like(x, dtype=torch.bool)
    mask[:, 0] = True
    held = Anchors(mask, torch.full_like(x, HELD))
    t, rows = scheduler.timesteps[i], compositor.rows(x.shape[0])
    out = guided_model_output(predict, x, i, t, rows, held, scheduler, compositor, 4.0, gradient)
    return out, compositor.evaluate(predict, x, t, rows)


def test_the_finite_difference_gradient_is_the_backward_one_where_the_jacobian_is_symmetric():
    """The exact score's x0 Jacobian is symmetric: the forward difference along the residual gives autograd's
    guidance. A model whose Jacobian is not (eps = A x, A lower triangular) tells the two apart: the difference reads
    J r, autograd J^T r, so ``"backward"`` stays for such a network."""
    sched = _scheduler()
    x = torch.randn(5, WINDOW, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    exact = _exact_eps(sched)
    fd, plain = _guided(exact, x, "finite_difference")
    bw, _ = _guided(exact, x, "backward")
    assert not torch.allclose(fd, plain, atol=1e-3)  # guidance moves the output
    assert torch.allclose(fd, bw, rtol=0, atol=1e-7 * float((bw - plain).abs().max()) + 1e-12)
    lower = torch.tril(torch.ones(WINDOW, WINDOW, dtype=torch.float64)) * 0.5

    def skewed(windows, t, rows):
        return windows @ lower.T

    fd, plain = _guided(skewed, x, "finite_difference")
    bw, _ = _guided(skewed, x, "backward")
    assert (fd - bw).abs().max() > 0.1 * (bw - plain).abs().max()


def test_the_finite_difference_step_is_sized_for_the_models_precision():
    """A model that computes in bfloat16 (latents in float32): the step is sqrt(eps) of bfloat16's, so the guided
    output stays within a few per cent of the float64 model's; a float32-sized step would be lost in its rounding."""
    sched = _scheduler()
    exact = _exact_eps(sched)

    def in_bfloat16(windows, t, rows):
        return exact(windows.to(torch.bfloat16).double(), t, rows).to(torch.bfloat16)

    x = torch.randn(64, WINDOW, generator=torch.Generator().manual_seed(8), dtype=torch.float64)
    reference, plain = _guided(exact, x, "finite_difference")
    low, low_plain = _guided(in_bfloat16, x.float(), "finite_difference")
    change, low_change = reference - plain, low.double() - low_plain.double()
    assert float((low_change - change).norm() / change.norm()) < 0.1


def test_the_rising_weight_is_the_exact_conditioning_weight_for_the_anchors_scale_between_w_r_and_four_w_r():
    from cdgs_gen.reconstruction import rising_weight

    mask = torch.tensor([[True, True, False], [True, False, False]])
    values = torch.tensor(
        [[0.5, -0.5, 9.0], [0.1, 9.0, 9.0]], dtype=torch.float64
    )  # the free positions' values unused
    held = Anchors(mask, values)
    # v = 0.25 and 0.01, the held values' mean squares: 1 + (1 - abar) / (abar v), between 4 and 16
    assert rising_weight(held, 4.0, 0.5).flatten().tolist() == [5.0, 16.0]
    assert rising_weight(held, 4.0, 0.9).flatten().tolist() == pytest.approx([4.0, 1 + 0.1 / 0.009])  # 1.44 < w_r
    assert rising_weight(held, 4.0, 0.99).flatten().tolist() == pytest.approx([4.0, 4.0])
    levels = [float(rising_weight(held, 2.0, a)[0]) for a in (0.05, 0.2, 0.4, 0.6, 0.8, 0.95)]
    assert levels == sorted(levels, reverse=True) and levels[0] == 8.0 and levels[-1] == 2.0
    with pytest.raises(ValueError, match="reconstruction_schedule.*'adaptive'"):
        CDGSConfig(reconstruction_schedule="adaptive")


def test_the_pieces_grown_from_two_anchors_meet_in_a_window_that_holds_both_and_follow_the_chains_law(monkeypatch):
    """x_0..3 = +2 and x_10..15 = -2 on a chain of 16, windows of 4 at stride 2: grown from both anchors, [2, 6)
    makes x_4, x_5 and [8, 12) x_8, x_9; the window [4, 8) left would end flush against x_8 and draw x_6, x_7 from
    x_4, x_5 alone. Moved to [5, 9) (sequential.bridge_shift) it holds x_5 and x_8 and draws x_6, x_7 between them:
    the mean squared step where the pieces meet, E (x_8 - x_7)^2, is then the chain's law given the x_5 and x_8 the
    sequence made (an AR(1) is Markov: Gaussian conditioning on the two ends): within a factor 2 by replacement at
    U = 1 (the default's), 1.5 with RePaint's resampling (U up to 4); without the move it is four times that or
    more."""
    import cdgs_gen.sequential as sequential_module

    length = 16
    mask = torch.zeros(1, length, dtype=torch.bool)
    mask[0, :4] = mask[0, 10:] = True
    values = torch.zeros(1, length, dtype=torch.float64)
    values[0, :4], values[0, 10:] = HELD, -HELD
    anchors = Anchors(mask, values)
    index = torch.arange(5, 9, dtype=torch.float64)  # x_5 .. x_8
    cov = RHO ** (index[:, None] - index[None]).abs()
    ends = [0, 3]
    gain = (cov[2, ends] @ torch.linalg.inv(cov[ends][:, ends])).double()  # x_7 given x_5 and x_8
    var = float(cov[2, 2] - gain @ cov[ends, 2])

    def meeting_steps(max_resample):
        sched = _scheduler()
        compositor = WindowCompositor({1: plan_windows(length, WINDOW, STRIDE)})
        latents = torch.randn(ROWS, length, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        config = CDGSConfig(method="sequential", num_candidates=1, harmonize_from=1.0, max_resample=max_resample)
        x = guided_search(
            _exact_eps(sched), latents, ResamplingScheduler(sched), compositor, config,
            generator=torch.Generator().manual_seed(2), anchors=anchors,
        ).latents  # fmt: skip
        assert torch.equal(x[mask.expand_as(x)], values.expand_as(x)[mask.expand_as(x)])  # the anchors held exactly
        mean = gain[0] * x[:, 5] + gain[1] * x[:, 8]
        law = float(((x[:, 8] - mean) ** 2 + var).mean())
        return float(((x[:, 8] - x[:, 7]) ** 2).mean()), law

    for max_resample, factor in ((1, 2.0), (4, 1.5)):
        with monkeypatch.context() as patch:
            bridged, law = meeting_steps(max_resample)
            patch.setattr(sequential_module, "bridge_shift", lambda *args: 0)
            flush, flush_law = meeting_steps(max_resample)
        assert law / factor < bridged < factor * law
        assert flush > 4 * flush_law
