"""Peak memory of a long video against its length, streamed (``frame_sink``) and in one piece, side by side.

    python -m cdgs_gen.eval.benchmarks.stream_bench [--lengths 49 193 769] [--steps 10]

Each (length, mode) runs in a fresh process on the demo video model (CPU): the default cdgs search, the
pipeline's own output (``output_type="np"``) in one piece, or the frames handed to an MP4 writer chunk by chunk when
streaming. Reported: the process's peak resident memory (MB; the loaded pipeline alone is in results.json), the
seconds, and the world's exact-likelihood check of the whole result (coherent: one subject throughout, every window in
distribution), on the latent frames that the demo VAE's encode recovers exactly from the frames 4k the sink gets.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from cdgs_gen.eval.benchmarks.common import benchmark_parser


def _child(length: int, stream: bool, steps: int, out: str) -> dict:
    import resource
    import time

    import imageio.v2 as imageio
    import numpy as np
    import torch

    from cdgs_gen.eval.benchmarks.world_grid import WORLDS, Runner
    from cdgs_gen.synthetic import check_coherence

    runner = Runner()
    pipe, world, threshold = runner.world("video")
    spec = WORLDS["video"]
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kept: list = []  # the latent frames, for the checker: the demo VAE's encode inverts its frames 4k exactly
    seen = [0]

    def keep(frames):
        for index in range(frames.shape[0]):
            if (seen[0] + index) % 4 == 0:
                pixels = torch.from_numpy(frames[index]).permute(2, 0, 1).float() * 2 - 1  # (3, H, W)
                kept.append(pipe.vae.encode(pixels[None, :, None]).latent_dist.mode()[0, :, 0])
        seen[0] += frames.shape[0]

    kwargs = dict(
        num_frames=length,
        num_inference_steps=steps,
        guidance_scale=1.0,
        max_sequence_length=32,
        generator=torch.Generator().manual_seed(0),
    )
    start = time.perf_counter()
    if stream:
        writer = imageio.get_writer(out, fps=8, codec="libx264", quality=8, macro_block_size=1)

        def sink(frames):
            for frame in frames:
                writer.append_data((frame * 255).round().astype(np.uint8))
            keep(frames)

        pipe(spec["prompt"], frame_sink=sink, **kwargs)
        writer.close()
    else:
        frames = pipe(spec["prompt"], output_type="np", **kwargs).frames[0]
        keep(frames)
    seconds = time.perf_counter() - start
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    latent = torch.stack(kept).double()  # (F_latent, 3, 8, 8)
    report = check_coherence(world, latent, 0, spec["window"], spec["stride"], threshold)
    return {
        "peak_mb": peak / 1024,
        "loaded_mb": base / 1024,
        "seconds": seconds,
        "frames": length,
        "latent_frames": int(latent.shape[0]),
        "coherent": report.coherent,
        "switches": report.switches,
    }


def main(argv: list[str] | None = None) -> int:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--lengths", type=int, nargs="+", default=[49, 193, 769])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--out", type=Path, default=Path("runs/stream"))
    parser.add_argument("--child", nargs=3, metavar=("LENGTH", "STREAM", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        length, stream, out = int(args.child[0]), args.child[1] == "1", args.child[2]
        print(json.dumps(_child(length, stream, args.steps, out)))
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    rows = {}
    for length in args.lengths:
        for stream in (False, True):
            out = str(args.out / f"stream_{length}.mp4")
            command = [sys.executable, "-m", "cdgs_gen.eval.benchmarks.stream_bench", "--steps", str(args.steps)]
            done = subprocess.run(
                [*command, "--child", str(length), "1" if stream else "0", out], capture_output=True, text=True
            )
            if done.returncode:
                raise SystemExit(done.stderr[-2000:])
            rows[(length, stream)] = json.loads(done.stdout.strip().splitlines()[-1])
            print(length, "streamed" if stream else "one piece", rows[(length, stream)], flush=True)
    lines = [
        f"Command: `python -m cdgs_gen.eval.benchmarks.stream_bench --lengths {' '.join(map(str, args.lengths))} "
        f"--steps {args.steps}` (demo video model, CPU, default cdgs search)",
        "",
        "| frames | one piece: peak RSS MB | streamed: peak RSS MB | one piece s | streamed s "
        "| coherent (one piece / streamed) |",
        "|---|---|---|---|---|---|",
    ]
    for length in args.lengths:
        a, b = rows[(length, False)], rows[(length, True)]
        lines.append(
            f"| {length} | {a['peak_mb']:.0f} | {b['peak_mb']:.0f} | {a['seconds']:.1f} | {b['seconds']:.1f} "
            f"| {a['coherent']} / {b['coherent']} |"
        )
    text = "\n".join(lines)
    (args.out / "results.md").write_text(text + "\n")
    named = {f"{k[0]}-{'streamed' if k[1] else 'one-piece'}": v for k, v in rows.items()}
    (args.out / "results.json").write_text(json.dumps(named, indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
