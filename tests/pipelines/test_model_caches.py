"""diffusers' cache hooks (first-block cache, pyramid attention broadcast, FasterCache) on the long-video pipeline
under every composition: each group of window rows keeps its own cache state, fresh at every run of the schedule.
Measured on the tiny CogVideoX transformer with 4 blocks (``python -m cdgs_gen.eval.benchmarks.cache_bench`` prints
the table)."""

import pytest
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.cache_bench import AttentionCounter, cache_configs
from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
from cdgs_gen.testing.tiny_components import tiny_cogvideox_components

CALL = dict(
    prompt="a fox",
    height=64,
    width=64,
    num_frames=25,
    num_inference_steps=6,
    max_sequence_length=16,
    guidance_scale=6.0,
    output_type="latent",
)
METHODS = {
    "multidiffusion": dict(method="multidiffusion", num_candidates=1),
    "cdgs": dict(method="cdgs", num_candidates=2),
    "cdgs-parallel": dict(search=CDGSConfig(method="cdgs", num_candidates=2, composition="overlap")),
}


def _run(config_of, settings):
    pipe = CDGSLongVideoPipeline(**tiny_cogvideox_components(num_layers=4))
    pipe.set_progress_bar_config(disable=True)
    config = config_of(pipe)
    if config is not None:
        pipe.transformer.enable_cache(config)
    counter = AttentionCounter(pipe.transformer)
    out = pipe(**CALL, **settings, generator=torch.Generator().manual_seed(0)).frames.double()
    return out, counter.rows


@pytest.fixture(scope="module")
def uncached():
    return {name: _run(lambda p: None, settings) for name, settings in METHODS.items()}


@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("cache", ["first-block", "pyramid", "faster"])
def test_every_cache_runs_under_every_method_close_to_the_uncached_output_and_skips_work(uncached, method, cache):
    def config_of(pipe):
        configs = cache_configs(pipe, threshold=0.2)
        return next(c for name, c in configs.items() if name.lower().startswith(cache))

    out, rows = _run(config_of, METHODS[method])
    reference, reference_rows = uncached[method]
    assert torch.isfinite(out).all()
    assert float((out - reference).norm() / reference.norm()) < 0.05
    assert rows < reference_rows  # attention work was skipped


@pytest.mark.parametrize("method", list(METHODS))
def test_caches_that_never_skip_leave_the_output_bit_identical(uncached, method):
    """A first-block cache with threshold 0 and pyramid attention broadcast recomputing every call skip nothing: the
    per-row-group contexts and state swaps change nothing else."""
    from diffusers import FirstBlockCacheConfig, PyramidAttentionBroadcastConfig

    reference, reference_rows = uncached[method]
    never = [
        lambda p: FirstBlockCacheConfig(threshold=0.0),
        lambda p: PyramidAttentionBroadcastConfig(
            spatial_attention_block_skip_range=1,
            spatial_attention_timestep_skip_range=(-1, 1001),
            current_timestep_callback=lambda: p.current_timestep,
        ),
    ]
    for config_of in never:
        out, rows = _run(config_of, METHODS[method])
        assert rows == reference_rows
        assert torch.equal(out, reference)


def test_one_cache_state_per_row_group_and_fresh_ones_for_every_window(monkeypatch):
    """Under the sequential default, each window's rows get their own state, started fresh: pyramid attention
    broadcast's iteration count at a window's first call is 0 for every window."""
    from diffusers.hooks.pyramid_attention_broadcast import PyramidAttentionBroadcastHook

    first_iterations = []
    original = PyramidAttentionBroadcastHook.new_forward

    def spy(self, module, *args, **kwargs):
        first_iterations.append(self.state.iteration)
        return original(self, module, *args, **kwargs)

    monkeypatch.setattr(PyramidAttentionBroadcastHook, "new_forward", spy)
    out, _ = _run(
        lambda p: cache_configs(p, 0.2)["pyramid attention broadcast"],
        dict(method="sequential", num_candidates=1),
    )
    blocks = 4
    per_call = [first_iterations[k] for k in range(0, len(first_iterations), blocks)]
    steps = CALL["num_inference_steps"]
    windows = len(per_call) // steps
    assert windows >= 3 and len(per_call) == windows * steps
    assert per_call == list(range(steps)) * windows  # 0 .. T-1 in every window: fresh state, one per window


def test_the_guidance_probes_of_an_anchored_call_run_in_full_beside_the_rows_cache_state(monkeypatch):
    """An image-to-video call guides the windows that hold the image; its gradient is read from a second evaluation
    at the same level a tiny step away (a probe). A first-block cache would take that step for no change and hand back
    the step's own output, and count the probe as a step: every probe runs with a fresh state instead, and the
    cached call stays the uncached one."""
    from cdgs_gen.pipelines.conditioning import ModelCaches

    seen = []
    original = ModelCaches.context

    def spy(self, rows, fresh=False):
        seen.append((rows.probe, fresh))
        return original(self, rows, fresh)

    image = torch.rand(3, 64, 64, generator=torch.Generator().manual_seed(2))
    settings = dict(method="cdgs", num_candidates=2, image=image)
    reference, _ = _run(lambda p: None, settings)
    monkeypatch.setattr(ModelCaches, "context", spy)
    out, _ = _run(lambda p: cache_configs(p, threshold=0.2)["first-block cache (threshold 0.2)"], settings)
    probes = [fresh for probe, fresh in seen if probe]
    assert probes and all(probes)
    assert any(not fresh for probe, fresh in seen if not probe)  # the steps keep their rows' states
    # at these six levels the cache skips no step of this call, so only the probes could move it (sharing the
    # steps' state they did: 0.021)
    assert float((out - reference).norm() / reference.norm()) < 0.005
