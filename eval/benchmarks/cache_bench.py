"""diffusers' cache hooks on the long-video pipeline under every method: how far each moves the output from the
uncached run, and how much attention work it skips, on the tiny CogVideoX transformer (random weights, 4 blocks).

    python -m cdgs_gen.eval.benchmarks.cache_bench [--frames 33] [--steps 12] [--layers 4]

Caches: first-block cache (``FirstBlockCacheConfig(threshold=...)``), pyramid attention broadcast (spatial attention
recomputed every 2nd call over the whole schedule) and FasterCache (attention every 2nd call, the unconditional batch
every 2nd call), each enabled with ``pipe.transformer.enable_cache(config)`` as diffusers documents it. Every method
gets one cache state per group of window rows (:class:`~cdgs_gen.pipelines.conditioning.ModelCaches`), fresh at
every run of the schedule. Columns: ``rel. diff`` is ||cached - uncached|| / ||uncached|| on the output latents (one
candidate, so the comparison is not a different candidate winning a ranking; ``cdgs (B = 4)`` shows the default as it
runs);
``attention skipped`` is 1 - (attention rows computed with the cache) / (without), counted at every block's
attention processor, scores included.
"""

from __future__ import annotations

import time

import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.eval.benchmarks.common import benchmark_parser

SETTINGS = {
    "multidiffusion": dict(method="multidiffusion", num_candidates=1),
    "sequential": dict(method="sequential", num_candidates=1),
    "cdgs (B = 1)": dict(method="cdgs", num_candidates=1),
    "cdgs (B = 4, default)": dict(method="cdgs"),
    "cdgs (parallel, B = 1)": dict(search=CDGSConfig(num_candidates=1, composition="overlap")),
}


def cache_configs(pipe, threshold: float) -> dict:
    from diffusers import FasterCacheConfig, FirstBlockCacheConfig, PyramidAttentionBroadcastConfig

    now = lambda: pipe.current_timestep  # noqa: E731 - the form diffusers' docs give
    whole = (-1, 1001)
    return {
        "none": None,
        f"first-block cache (threshold {threshold})": FirstBlockCacheConfig(threshold=threshold),
        "pyramid attention broadcast": PyramidAttentionBroadcastConfig(
            spatial_attention_block_skip_range=2,
            spatial_attention_timestep_skip_range=whole,
            current_timestep_callback=now,
        ),
        "FasterCache": FasterCacheConfig(
            spatial_attention_block_skip_range=2,
            spatial_attention_timestep_skip_range=whole,
            unconditional_batch_skip_range=2,
            unconditional_batch_timestep_skip_range=whole,
            current_timestep_callback=now,
            tensor_format="BFCHW",
        ),
    }


class AttentionCounter:
    """Counts the rows every attention processor of a transformer computes."""

    def __init__(self, transformer):
        self.rows = 0
        for block in transformer.transformer_blocks:
            inner = block.attn1.processor

            def counted(attn, hidden_states, *args, _inner=inner, **kwargs):
                self.rows += hidden_states.shape[0]
                return _inner(attn, hidden_states, *args, **kwargs)

            block.attn1.processor = counted


def main(argv=None) -> dict:
    from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
    from cdgs_gen.testing.tiny_components import tiny_cogvideox_components

    parser = benchmark_parser(__doc__)
    parser.add_argument("--frames", type=int, default=33)
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--threshold", type=float, default=0.2)
    args = parser.parse_args(argv)
    if args.layers < 2:
        parser.error(f"--layers must be >= 2 (the first-block cache needs a block after the first), got {args.layers}")
    call = dict(
        prompt="a fox",
        height=64,
        width=64,
        num_frames=args.frames,
        num_inference_steps=args.steps,
        max_sequence_length=16,
        guidance_scale=6.0,
        output_type="latent",
    )
    results = {}
    print("| method | cache | rel. diff | attention skipped | s |")
    print("|---|---|---|---|---|")
    for method, settings in SETTINGS.items():
        reference, reference_rows = None, None
        for name in cache_configs(None, args.threshold):
            pipe = CDGSLongVideoPipeline(**tiny_cogvideox_components(num_layers=args.layers))
            pipe.set_progress_bar_config(disable=True)
            config = cache_configs(pipe, args.threshold)[name]
            if config is not None:
                pipe.transformer.enable_cache(config)
            counter = AttentionCounter(pipe.transformer)
            start = time.perf_counter()
            out = pipe(**call, **settings, generator=torch.Generator().manual_seed(0)).frames.double()
            seconds = time.perf_counter() - start
            if reference is None:
                reference, reference_rows = out, counter.rows
            diff = float((out - reference).norm() / reference.norm())
            skipped = 1 - counter.rows / reference_rows
            results[(method, name)] = dict(rel_diff=diff, skipped=skipped, seconds=seconds)
            print(f"| {method} | {name} | {diff:.4f} | {skipped:.2f} | {seconds:.1f} |", flush=True)
    return results


if __name__ == "__main__":
    main()
