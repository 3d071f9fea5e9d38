"""The anchor benchmark's anchors are true windows of the world, and its border check catches a discontinuity."""

from types import SimpleNamespace

import pytest
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks import anchor_bench
from cdgs_gen.eval.benchmarks.anchor_bench import (
    _styles_kept,
    _styles_kept_through_blend,
    _true_window,
    anchor_seam,
    straddling_in_distribution,
    worst_gap_seam,
)
from cdgs_gen.eval.benchmarks.world_grid import Runner
from cdgs_gen.pipelines.panorama_body import vae_encode
from cdgs_gen.synthetic import PanoramaWorld, load_demo_panorama, nll_threshold


def test_anchors_are_world_samples_the_decode_does_not_clamp(monkeypatch):
    world = PanoramaWorld().smooth()
    vae = load_demo_panorama(world="smooth").vae
    clamped_first_draws = 0
    for seed, style in enumerate(world.style_names() * 3):
        z = _true_window(world, style, 16, seed)
        assert float(z.abs().max()) <= 1
        round_trip = vae_encode(vae, vae.decode(z.float()).sample)[0].double()
        assert torch.allclose(round_trip, z[0].double(), atol=1e-5)  # the anchor's pixels give back the sample
        monkeypatch.setattr(anchor_bench, "TRUE_ANCHORS", False)
        first = _true_window(world, style, 16, seed)
        monkeypatch.setattr(anchor_bench, "TRUE_ANCHORS", True)
        clamped_first_draws += float(first.abs().max()) > 1
    assert clamped_first_draws > 0  # the first draws (the benchmark before stop 40) include clamped ones


def test_the_border_check_passes_a_world_sample_and_fails_a_cut_between_two_styles():
    world = PanoramaWorld().smooth()
    strict = nll_threshold(world, 16) + 0.5
    styles = world.style_names()
    gen = torch.Generator().manual_seed(0)
    whole = world.sample(styles[0], 64, 1, gen)[0].double()
    assert straddling_in_distribution(world, whole, 2, [16], strict)
    other = world.sample(styles[1], 64, 1, gen)[0].double()
    cut = torch.cat([whole[..., :16], other[..., 16:]], dim=-1)
    assert not straddling_in_distribution(world, cut, 2, [16], strict)
    assert straddling_in_distribution(world, cut, 2, [40], strict)  # a border far from the cut sees one scene


def test_two_styles_can_pass_every_border_crop_only_through_a_cut_in_the_middle_unless_the_gap_is_long():
    """The benchmark's two-style layouts: photos at both ends of 64 latent columns leave no room for a transition
    between the crops across their borders (only a cut at 31-33 passes), 128 columns leave 67 places for it."""
    world = PanoramaWorld().smooth()
    strict = nll_threshold(world, 16) + 0.5
    styles = world.style_names()
    gen = torch.Generator().manual_seed(0)
    for length, borders, passing in ((64, [16, 48], {31, 32, 33}), (128, [16, 112], set(range(31, 98)))):
        a, b = (world.sample(style, length, 1, gen)[0].double() for style in styles[:2])
        cuts = {
            c
            for c in range(2, length - 1)  # a cut at 1 or L - 1 would put the photo itself in the other style
            if straddling_in_distribution(world, torch.cat([a[..., :c], b[..., c:]], dim=-1), 2, borders, strict)
        }
        assert cuts == passing


class _Worlds:
    """The two things ``anchor_seam`` reads of a benchmark runner: the world's pipeline and the world (no calibration
    run), and the runner's seam measure."""

    seam = staticmethod(Runner.seam)
    seam_profile = staticmethod(Runner.seam_profile)

    def __init__(self):
        self.pipe, self.panorama = load_demo_panorama(world="smooth"), PanoramaWorld().smooth()

    def world(self, name, variant):
        return self.pipe, self.panorama


def test_the_seam_bound_is_a_percentile_of_the_worlds_own_sets_and_a_step_exceeds_it():
    runner = _Worlds()
    styles = runner.panorama.style_names()
    gen = torch.Generator().manual_seed(5)
    own = [runner.panorama.sample(styles[k % 4], 64, 1, gen)[0] for k in range(8)]
    result = anchor_seam(runner, "panorama", "smooth", own, [16], sets=40)
    assert 0.5 < result["anchor_seam_world"] < 1.5  # the median of 40 sets of 8: about 1 (its definition)
    assert result["anchor_seam_bound"] > result["anchor_seam_world"]  # a percentile above the median
    assert result["anchor_seam"] <= result["anchor_seam_bound"]  # 8 more world samples: within
    stepped = [torch.cat([z[..., :16], z[..., 16:] + 0.1], dim=-1) for z in own]  # a 13/255 step at the border
    assert (
        anchor_seam(runner, "panorama", "smooth", stepped, [16], sets=40)["anchor_seam"]
        > 3 * result["anchor_seam_bound"]
    )


def test_the_worst_gap_finds_a_step_away_from_the_anchors_and_the_worlds_own_samples_stay_within_its_bound():
    runner = _Worlds()
    styles = runner.panorama.style_names()
    gen = torch.Generator().manual_seed(6)
    own = [runner.panorama.sample(styles[k % 4], 64, 1, gen)[0] for k in range(8)]
    anchored = [*range(16), *range(48, 64)]
    clean = worst_gap_seam(runner, "panorama", "smooth", own, anchored, sets=10)
    assert clean["worst_gap_seam"] <= 1.5 * clean["worst_gap_bound"]  # 8 more world samples: about the bound
    stepped = [torch.cat([z[..., :30], z[..., 30:] + 0.1], dim=-1) for z in own]  # a step in the generated part
    result = worst_gap_seam(runner, "panorama", "smooth", stepped, anchored, sets=10)
    assert result["worst_gap"] == 30 and result["worst_gap_seam"] > 3 * result["worst_gap_bound"]
    inside = [torch.cat([z[..., :8], z[..., 8:] + 0.1], dim=-1) for z in own]  # inside an anchor: not its gap
    assert worst_gap_seam(runner, "panorama", "smooth", inside, anchored, sets=10)["worst_gap"] != 8


def test_styles_kept_reads_the_styles_not_the_distribution():
    def report(styles):
        switches = sum(a != b for a, b in zip(styles, styles[1:]))
        return SimpleNamespace(styles=styles, switches=switches)

    assert _styles_kept(report(["a", "a", "a"]), "a", "a")
    assert not _styles_kept(report(["a", "b", "a"]), "a", "a")  # left and back: a switch where none is needed
    assert _styles_kept(report(["a", "a", "b"]), "a", "b")  # the one switch two styles need
    assert not _styles_kept(report(["a", "b", "a", "b"]), "a", "b")  # three where one is needed
    assert not _styles_kept(report(["b", "b", "b"]), "a", "a")  # the anchor's style lost


def test_styles_kept_through_a_blend_allows_one_windows_width_of_blended_windows_between_two_styles():
    def report(styles, ood=None):
        switches = sum(a != b for a, b in zip(styles, styles[1:]))
        ood = ood if ood is not None else [False] * len(styles)
        return SimpleNamespace(styles=styles, switches=switches, out_of_distribution=ood)

    reach = 2  # window / stride of the worlds' plans
    blended = report(["a", "a", "c", "b", "b"], [False, False, True, False, False])
    assert not _styles_kept(blended, "a", "b")  # a blend named as a third style reads as a second switch
    assert _styles_kept_through_blend(blended, "a", "b", reach)
    assert _styles_kept_through_blend(report(["a", "c", "c", "b"], [False, True, True, False]), "a", "b", reach)
    # a window of a third style in the world's distribution is a third style, not a blend
    assert not _styles_kept_through_blend(report(["a", "a", "c", "b", "b"]), "a", "b", reach)
    # more than one window's width of them is not one transition
    wide = report(["a", "c", "c", "c", "b"], [False, True, True, True, False])
    assert not _styles_kept_through_blend(wide, "a", "b", reach)
    # back to the first style after the blend: two transitions
    back = report(["a", "c", "a", "b", "b"], [False, True, False, False, False])
    assert not _styles_kept_through_blend(back, "a", "b", reach)
    assert not _styles_kept_through_blend(report(["a", "a", "a"], [False] * 3), "a", "b", reach)  # b never reached
    assert not _styles_kept_through_blend(report(["b", "b", "b"], [False] * 3), "a", "b", reach)
    # one style: the plain check (no blend allowed where nothing has to change)
    assert not _styles_kept_through_blend(report(["a", "c", "a"], [False, True, False]), "a", "a", reach)
    assert _styles_kept_through_blend(report(["a", "a", "a"]), "a", "a", reach)


def test_set_changes_the_cdgs_rows_config_and_refuses_an_unknown_field(monkeypatch, tmp_path, capsys):
    seen = []

    class Stop(Exception):
        pass

    def fake_run(runner, method, *args, **kwargs):
        seen.append(anchor_bench.METHODS[method]("panorama"))
        raise Stop  # the config is what this test reads; no world is sampled

    monkeypatch.setattr(anchor_bench, "run_panorama", fake_run)
    monkeypatch.setattr(anchor_bench, "Runner", lambda **kwargs: None)
    monkeypatch.setattr(anchor_bench, "CDGS_CHANGES", {})
    with pytest.raises(Stop):
        anchor_bench.main(
            ["--settings", "left", "--methods", "cdgs", "--set", "inversion_steps=3", "--out", str(tmp_path)]
        )
    assert seen[0].inversion_steps == 3 and seen[0] == CDGSConfig.panorama(inversion_steps=3)
    with pytest.raises(SystemExit) as refused:
        anchor_bench.main(["--settings", "left", "--set", "not_a_field=1", "--out", str(tmp_path)])
    assert refused.value.code == 2 and "not_a_field" in capsys.readouterr().err


def test_steps_samples_the_anchored_call_on_that_schedule_with_the_population_the_pipeline_runs(monkeypatch):
    """--steps 4: the call is made at 4 steps with one generator per candidate of the few-step default (3), not the
    world's own 50 steps and the default's 4 candidates (a mismatched generator list is refused by the pipeline)."""
    calls = []

    class Stop(Exception):
        pass

    class RecordingPipe:
        vae = SimpleNamespace(decode=lambda z: SimpleNamespace(sample=torch.zeros(1, 3, 64, 128)))

        def __call__(self, *args, **kwargs):
            calls.append(kwargs)
            raise Stop  # what the call was asked for is what this test reads

    world = PanoramaWorld().smooth()
    for steps, population in ((4, 3), (None, CDGSConfig.panorama().population)):
        runner = Runner(steps=steps)
        monkeypatch.setattr(runner, "world", lambda name, variant="default": (RecordingPipe(), world, 1.0, 1.0))
        with pytest.raises(Stop):
            anchor_bench.run_panorama(runner, "cdgs", 1, False, "smooth-flow", "left")
        assert calls[-1]["num_inference_steps"] == (steps or anchor_bench.WORLDS["panorama"]["steps"])
        assert len(calls[-1]["generator"]) == population


def test_first_seed_draws_the_second_seed_set_not_the_first(monkeypatch):
    """--first-seed 20 makes seed 20 the first call's seed: its generators are seed 20's (100000 * 20 + k), and the
    anchor photo is seed 20's true window, not seed 0's."""
    calls = []

    class Stop(Exception):
        pass

    decoded = []

    def decode(z):
        decoded.append(z)
        return SimpleNamespace(sample=torch.zeros(1, 3, 64, 128))

    class RecordingPipe:
        vae = SimpleNamespace(decode=decode)

        def __call__(self, *args, **kwargs):
            calls.append(kwargs)
            raise Stop

    world = PanoramaWorld().smooth()
    runner = Runner()
    monkeypatch.setattr(runner, "world", lambda name, variant="default": (RecordingPipe(), world, 1.0, 1.0))
    for first in (0, 20):
        monkeypatch.setattr(anchor_bench, "FIRST_SEED", first)
        with pytest.raises(Stop):
            anchor_bench.run_panorama(runner, "cdgs", 1, False, "smooth", "left")
    first_set, second_set = calls
    assert [g.initial_seed() for g in second_set["generator"]] == [100_000 * 20 + k for k in range(4)]
    assert [g.initial_seed() for g in first_set["generator"]] == list(range(4))
    assert len(decoded) == 2 and not torch.equal(decoded[0], decoded[1])  # each set's anchor is its own seed's
