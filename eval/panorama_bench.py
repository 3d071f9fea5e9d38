"""Seconds and UNet window-evaluations per panorama for each method, side by side in one run (tiny model, CPU).

    python -m cdgs_gen.eval.panorama_bench [--width 768] [--steps 10] [--candidates 4] [--max-resample 4]

Random-weight tiny Stable Diffusion components (cdgs_gen.eval.tiny_components): the numbers measure the search's
cost structure (model evaluations, time per evaluation, where the time goes), not image quality. A window
evaluation is one window through the UNet with both CFG branches.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from cdgs_gen.eval.tiny_components import tiny_sd_components
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=768)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--candidates", type=int, default=4)
    parser.add_argument("--max-resample", type=int, default=4)
    parser.add_argument("--stride", type=int, default=8)
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    with tempfile.TemporaryDirectory() as tmp:
        pipe = CDGSPanoramaPipeline(**tiny_sd_components(Path(tmp)))
    pipe.set_progress_bar_config(disable=True)
    unet_seconds = [0.0]
    forward = pipe.unet.forward

    def timed(*a, **k):
        start = time.perf_counter()
        out = forward(*a, **k)
        unet_seconds[0] += time.perf_counter() - start
        return out

    pipe.unet.forward = timed
    rows = {}
    for method in ("multidiffusion", "resample", "cdgs"):
        b = 1 if method == "multidiffusion" else args.candidates
        unet_seconds[0] = 0.0
        start = time.perf_counter()
        out = pipe(
            "a panorama",
            height=args.height,
            width=args.width,
            num_inference_steps=args.steps,
            method=method,
            num_candidates=b,
            max_resample=args.max_resample,
            stride=args.stride,
            output_type="latent",
            generator=torch.Generator().manual_seed(0),
        )
        seconds = time.perf_counter() - start
        rows[method] = {"seconds": seconds, "unet_seconds": unet_seconds[0], "evals": out.window_evaluations}
    base = rows["multidiffusion"]
    base_evals = sum(base["evals"].values())
    print(
        f"\ntiny SD, {args.height}x{args.width} px, T={args.steps}, stride {args.stride}, B={args.candidates}, "
        f"U_T={args.max_resample} (CPU, {torch.get_num_threads()} threads)"
    )
    print(f"{'method':<16}{'window evals':>14}{'x MD':>7}{'seconds':>10}{'x MD':>7}{'in UNet':>9}  by phase")
    for method, r in rows.items():
        evals = sum(r["evals"].values())
        print(
            f"{method:<16}{evals:>14}{evals / base_evals:>7.1f}{r['seconds']:>10.2f}"
            f"{r['seconds'] / base['seconds']:>7.1f}{r['unet_seconds'] / r['seconds']:>9.0%}  {r['evals']}"
        )
    return rows


if __name__ == "__main__":
    main()
