"""Outputs of a fixed set of calls, recorded once and checked after a change that must not change behaviour (the
architecture restructure): every method on both demo pipelines, anchored, streamed, a callback and a cache.

    python tests/golden_outputs.py --record tests/golden/outputs.pt     # on the tree before the change
    python tests/golden_outputs.py --check tests/golden/outputs.pt      # after it: one line per call, exit 1 if any
                                                                        # output moved by more than --atol

    python tests/golden_outputs.py --check tests/golden/outputs.pt --parallel   # also: the cdgs calls on two gloo
                                                                        # processes, in both modes, against the
                                                                        # recorded one-process outputs

Not a pytest test: the recorded tensors are this machine's CPU arithmetic, and a search's discrete choices (which
candidate a prune keeps) can flip on another CPU's last bits. Run both sides on one machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch


def _panorama_calls():
    from cdgs_gen import CDGSConfig

    base = dict(prompt="a wide landscape panorama", height=64, width=256, num_inference_steps=4, output_type="latent")
    image = np.full((64, 128, 3), 0.6, dtype=np.float32)
    return {
        "panorama/multidiffusion": dict(base, method="multidiffusion", num_candidates=1),
        "panorama/spotdiffusion": dict(base, method="spotdiffusion", num_candidates=1),
        "panorama/sequential": dict(base, method="sequential", num_candidates=1),
        "panorama/resample": dict(base, method="resample", num_candidates=1, max_resample=2),
        "panorama/cdgs": dict(base, method="cdgs"),
        "panorama/cdgs-no-pass": dict(base, search=CDGSConfig(harmonize_from=1.0)),
        "panorama/cdgs-parallel": dict(base, search=CDGSConfig(composition="overlap", max_resample=2)),
        "panorama/paper": dict(base, search=CDGSConfig.paper_panorama(num_candidates=2)),
        "panorama/anchored": dict(base, method="cdgs", image=image, image_position="left"),
        "panorama/circular": dict(base, method="cdgs", circular_padding=True),
        "panorama/callback": dict(base, method="cdgs", callback_on_step_end=_halve_guidance),
    }


def _video_calls():
    base = dict(prompt="a subject moving", num_frames=25, num_inference_steps=4, output_type="latent")
    clip = np.full((9, 64, 64, 3), 0.5, dtype=np.float32)
    return {
        "video/multidiffusion": dict(base, method="multidiffusion", num_candidates=1),
        "video/sequential": dict(base, method="sequential", num_candidates=1),
        "video/cdgs": dict(base, method="cdgs"),
        "video/continued": dict(base, method="cdgs", video=clip),
    }


def _halve_guidance(pipe, i, t, kwargs):
    pipe._guidance_scale = pipe._guidance_scale * 0.5
    return kwargs


def run_all() -> dict[str, torch.Tensor]:
    from cdgs_gen.synthetic import load_demo_panorama, load_demo_video

    torch.set_num_threads(1)  # one reduction order
    outputs = {}
    for load, calls, field in (
        (load_demo_panorama, _panorama_calls(), "images"),
        (load_demo_video, _video_calls(), "frames"),
    ):
        pipe = load()
        pipe.set_progress_bar_config(disable=True)
        for name, kwargs in calls.items():
            out = pipe(**kwargs, generator=torch.Generator().manual_seed(7))
            outputs[name] = getattr(out, field).detach().float().cpu()
            outputs[name + "/nfe"] = torch.tensor(float(sum(out.window_evaluations.values())))
    return outputs


# the calls run again on two processes (their populations of 4 split in both modes)
PARALLEL_CALLS = ("panorama/cdgs", "panorama/cdgs-parallel", "video/cdgs")


def _parallel_worker(rank: int, world: int, port: int, out: str) -> None:
    import torch.distributed as dist

    from cdgs_gen.synthetic import load_demo_panorama, load_demo_video

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    torch.set_num_threads(1)
    calls = {**_panorama_calls(), **_video_calls()}
    pipes = {"panorama": load_demo_panorama(), "video": load_demo_video()}
    results = {}
    for name in PARALLEL_CALLS:
        kind = name.split("/")[0]
        pipe = pipes[kind]
        pipe.set_progress_bar_config(disable=True)
        for mode in ("candidates", "windows"):
            out_ = pipe(**calls[name], generator=torch.Generator().manual_seed(7), parallel=mode)
            if rank == 0:
                results[f"{name}@{mode}"] = getattr(out_, "images" if kind == "panorama" else "frames").float().cpu()
    if rank == 0:
        torch.save(results, out)
    dist.barrier()
    dist.destroy_process_group()


def run_parallel() -> dict[str, torch.Tensor]:
    import socket
    import tempfile

    import torch.multiprocessing as mp

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "parallel.pt")
        mp.spawn(_parallel_worker, args=(2, port, out), nprocs=2, join=True)
        return torch.load(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--record", type=Path)
    what.add_argument("--check", type=Path)
    parser.add_argument("--atol", type=float, default=1e-5)
    parser.add_argument("--parallel", action="store_true", help="with --check: the cdgs calls on two gloo processes")
    args = parser.parse_args(argv)
    outputs = run_all()
    if args.record:
        args.record.parent.mkdir(parents=True, exist_ok=True)
        torch.save(outputs, args.record)
        print(f"recorded {len(outputs)} outputs in {args.record}")
        return 0
    recorded = torch.load(args.check)
    moved = 0
    for name in sorted(set(recorded) | set(outputs)):
        if name not in recorded or name not in outputs:
            print(f"{name}: {'new' if name not in recorded else 'gone'}")
            moved += 1
            continue
        a, b = recorded[name], outputs[name]
        if a.shape != b.shape:
            print(f"{name}: shape {tuple(a.shape)} -> {tuple(b.shape)}")
            moved += 1
            continue
        diff = float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
        ok = diff <= args.atol
        moved += not ok
        print(f"{name}: max |difference| {diff:.3g} {'ok' if ok else 'MOVED'}")
    print(f"{len(outputs) - moved} of {len(outputs)} unchanged")
    if args.parallel:
        parallel = run_parallel()
        off = 0
        for name, value in sorted(parallel.items()):
            diff = float((recorded[name.split("@")[0]].double() - value.double()).abs().max())
            off += diff > args.atol
            print(f"{name}: max |difference| from the recorded one-process output {diff:.3g}")
        print(f"{len(parallel) - off} of {len(parallel)} parallel runs give the recorded output")
        moved += off
    return 1 if moved else 0


if __name__ == "__main__":
    sys.exit(main())
