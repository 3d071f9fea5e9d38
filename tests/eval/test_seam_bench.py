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
