"""The anchor benchmark's anchors are true windows of the world, and its border check catches a discontinuity."""

import torch

from cdgs_gen.eval.benchmarks import anchor_bench
from cdgs_gen.eval.benchmarks.anchor_bench import _true_window, straddling_in_distribution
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
