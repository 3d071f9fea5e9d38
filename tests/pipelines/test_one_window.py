"""At a size that fits one window there is nothing to compose: the default call is the diffusers parent -- its latents,
through no more model evaluations -- on every pipeline; best-of-N stays available when asked for."""

import pytest
import torch
from pipeline_kinds import KINDS, kind_params


def _native(kind, pipe) -> dict:
    """The kind's small call at the pipeline's native size (one window), with no window argument."""
    kwargs = kind.inputs(output_type="pt")
    kwargs.pop("window_size", None)
    kwargs.pop("window_frames", None)
    if kind.output == "images":
        side = pipe._default_window() * pipe.vae_scale_factor
        kwargs.update(height=side, width=side)
    else:
        kwargs["num_frames"] = (pipe.native_latent_frames() - 1) * pipe.vae_scale_factor_temporal + 1
    return kwargs


def _counted(model):
    """Counts the rows the model is asked for (a CFG pair, batched or not, is what the parent asks too)."""
    calls = {"rows": 0}
    forward = model.forward

    def counting(*args, **kwargs):
        sample = args[0] if args else kwargs.get("hidden_states", kwargs.get("sample"))
        calls["rows"] += len(sample) if isinstance(sample, list) else int(sample.shape[0])  # Z-Image takes a list
        return forward(*args, **kwargs)

    model.forward = counting
    return calls


@pytest.fixture(params=kind_params())
def kind(request):
    return KINDS[request.param]


def test_the_default_at_one_window_is_the_parent(kind, tmp_path):
    components = kind.components(tmp_path)
    parent = kind.parent(**components, **kind.extra)
    parent.set_progress_bar_config(disable=True)
    ours = kind.pipe(tmp_path, components)
    kwargs = _native(kind, ours)
    model = getattr(ours, "transformer", None) or ours.unet
    calls = _counted(model)
    expected = kind.images(parent(**{**kwargs, "generator": torch.Generator().manual_seed(3)}))
    parent_rows = calls["rows"]
    calls["rows"] = 0
    out = ours(**{**kwargs, "generator": torch.Generator().manual_seed(3)})
    got = kind.images(out)
    assert got.shape == expected.shape
    assert torch.allclose(got.float(), expected.float(), atol=1e-4), (got - expected).abs().max()
    assert 0 < calls["rows"] <= parent_rows, (calls["rows"], parent_rows)
    assert out.scores is None  # nothing ranked


def test_best_of_n_at_one_window_is_kept_when_asked_for(kind, tmp_path):
    ours = kind.pipe(tmp_path)
    kwargs = _native(kind, ours)
    out = ours(**{**kwargs, "generator": torch.Generator().manual_seed(3)}, num_candidates=2)
    assert out.scores is not None and out.scores.shape == (1, 1)
    assert out.window_evaluations.get("final", 0) > 0
