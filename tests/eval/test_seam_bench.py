"""seam_bench's command line: ``--set`` runs the default row with the given fields changed."""

from types import SimpleNamespace

import pytest
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks import seam_bench


class _Stop(Exception):
    pass


def test_set_runs_the_default_row_with_the_fields_changed_and_refuses_an_unknown_one(monkeypatch, capsys):
    seen = []

    class FakePipe:  # records each row's config; stops at the first searched row (no world is sampled)
        def set_progress_bar_config(self, **kwargs):
            pass

        def __call__(self, *args, search, **kwargs):
            seen.append(search)
            if search.method != "multidiffusion":
                raise _Stop
            return SimpleNamespace(images=torch.zeros(4, 4, 8, 128), window_evaluations={"sample": 1})

    monkeypatch.setattr(seam_bench, "load_demo_panorama", lambda **kwargs: FakePipe())
    monkeypatch.setattr(seam_bench, "nll_threshold", lambda world, window: 0.0)
    with pytest.raises(_Stop):
        seam_bench.main(["--seeds", "4", "--kinds", "panorama", "--models", "trained", "--set", "harmonize_from=0.7"])
    assert [c.method for c in seen] == ["multidiffusion", "cdgs"]
    assert seen[1] == CDGSConfig.panorama(harmonize_from=0.7)
    assert "default, harmonize_from=0.7" not in capsys.readouterr().out  # the row is printed after it ran
    for bad in ("not_a_field=1", "harmonize_from=7"):
        with pytest.raises(SystemExit) as refused:
            seam_bench.main(["--kinds", "panorama", "--set", bad])
        assert refused.value.code == 2 and bad.split("=")[0] in capsys.readouterr().err


def test_two_seed_sets_print_a_third_row_pooling_every_sample_of_both(monkeypatch, capsys):
    made = []

    class FakePipe:  # a different latent draw per call: multidiffusion, then the two sets of each row
        def set_progress_bar_config(self, **kwargs):
            pass

        def __call__(self, prompts, *args, **kwargs):
            gen = torch.Generator().manual_seed(len(made))
            z = torch.randn(len(prompts), 4, 8, 128, generator=gen)
            z[..., ::8] *= 1.0 + len(made)  # every set its own seam, so pooling both differs from either
            made.append(z)
            return SimpleNamespace(images=z, window_evaluations={"sample": 1})

    monkeypatch.setattr(seam_bench, "load_demo_panorama", lambda **kwargs: FakePipe())
    monkeypatch.setattr(seam_bench, "nll_threshold", lambda world, window: 0.0)
    monkeypatch.setattr(seam_bench, "check_every_offset", lambda *args: SimpleNamespace(coherent=True))
    rows = seam_bench.main(["--seeds", "4", "--kinds", "panorama", "--models", "trained", "--set", "eta=0.0"])
    name = "default, eta=0.0"
    first, second = (seam_bench.sample_energies(z.double(), 2, 8) for z in made[1:3])
    both = rows[("panorama", "trained", name, "0+500000")]["pooled"]
    assert both == pytest.approx(seam_bench.pooled_ratio(first + second))
    one, other = (rows[("panorama", "trained", name, s)]["pooled"] for s in (0, 500_000))
    assert min(one, other) < both < max(one, other)
    assert f"| panorama | trained | {name} | 0+500000 (all 8) | {both:.3f} |" in capsys.readouterr().out
