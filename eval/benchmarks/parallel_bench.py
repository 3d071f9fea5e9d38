"""What one generation spread over processes communicates, and what that predicts for GPUs.

    python -m cdgs_gen.eval.benchmarks.parallel_bench                        # 1, 2 and 4 CPU processes (gloo)
    python -m cdgs_gen.eval.benchmarks.parallel_bench --processes 1,2 --steps 6 --geometry sd2-panorama

Each process count runs in fresh processes under ``torch.distributed.run`` (gloo on this CPU), at the real latent
geometry of the two products, with the core's search and an exact, nearly free denoiser (the data N(0, I): the
model output is ``sqrt(1 - abar) x``), so what is measured is the search's own communication at the sizes a real
run moves, not the model:

* ``sd2-panorama``: SD 2 base at 512 x 4608 px, latent 4 x 64 x 576, 64-px windows at stride 32 (17 windows), fp16
  accounting (the tensors here are fp32; bytes are reported as fp16, i.e. halved);
* ``cogvideox-video``: CogVideoX-2B at 349 frames, latent 88 x 16 x 60 x 90, 13-frame windows at stride 7.

For every case: the wall seconds, the seconds inside collectives per phase (a step, a prune, the final ranking),
the megabytes each process received per step and per prune, and the window rows the busiest process evaluated
against the total (the load balance). Then a model of GPU scaling from those counts: per process

    t(P) = rows_busiest(P) * t_window + collectives(P) * latency + bytes(P) / bandwidth

where ``t_window`` is one window evaluation (a CFG pair) of the real model at fp16 on one GPU, ``latency`` one
collective's fixed cost and ``bandwidth`` what one GPU receives per second in an all-gather. These three are inputs
(``--window-ms``, ``--latency-us``, ``--bandwidth-gbs``), not measured here: no GPU is needed to count rows and bytes,
and the defaults are labelled as the assumptions they are. ``rows_busiest`` for 8 processes is counted exactly from
the one-process run's calls (the shares are a pure function of the rows of each call).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cdgs_gen import SearchHooks
from cdgs_gen.eval.benchmarks.common import benchmark_parser

MODULE = "cdgs_gen.eval.benchmarks.parallel_bench"
GEOMETRIES = {
    # name: (latent shape without batch, windowed axis, window, stride, population, accounted bytes per element)
    "sd2-panorama": ((4, 64, 576), 3, 64, 32, 10, 2),
    "cogvideox-video": ((88, 16, 60, 90), 1, 13, 7, 4, 2),
}
# (label, method / composition, parallel mode, population override)
CASES = [
    ("cdgs (sequential, prune every window)", dict(method="cdgs"), "candidates", None),
    ("cdgs (parallel search, prunes)", dict(method="cdgs", composition="overlap"), "candidates", None),
    ("multidiffusion (B = 1)", dict(method="multidiffusion"), "windows", 1),
]
# Assumed one-window-evaluation times (CFG pair, fp16, one H100-class GPU); replace them with your card's numbers.
DEFAULT_WINDOW_MS = {"sd2-panorama": 25.0, "cogvideox-video": 900.0}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_case(geometry: str, case: tuple, steps: int, group) -> dict:
    import torch
    from diffusers import DDIMScheduler

    from cdgs_gen import CDGSConfig, ResamplingScheduler, WindowCompositor, guided_search, plan_windows

    shape, axis, window, stride, population, _ = GEOMETRIES[geometry]
    label, settings, mode, b_override = case
    b = b_override or population
    scheduler = DDIMScheduler(clip_sample=False)
    scheduler.set_timesteps(steps)
    table = scheduler.alphas_cumprod.double()
    calls: list[list[int]] = []  # the candidate of every row of every model call (for the 8-process balance)
    rows_here = [0]

    def predict(windows, t, rows):  # the exact denoiser of N(0, I) data: E[eps | x_t] = sqrt(1 - abar) x_t
        rows_here[0] += windows.shape[0]
        abar = float(table[int(t)])
        return windows * (1 - abar) ** 0.5

    def recording(windows, t, rows):
        calls.append(rows.sample_index.tolist())
        return predict(windows, t, rows)

    compositor = WindowCompositor({axis: plan_windows(shape[axis - 1], window, stride)})
    config = CDGSConfig.preset("panorama" if axis == 3 else "video", num_candidates=b, return_history=True, **settings)
    generators = [torch.Generator().manual_seed(k) for k in range(b)]
    latents = torch.cat([torch.randn(1, *shape, generator=g) for g in generators])
    start = time.perf_counter()
    result = guided_search(
        recording if group is None else predict,
        latents,
        ResamplingScheduler(scheduler),
        compositor,
        config,
        generator=generators,
        group=group,
        hooks=SearchHooks(progress_bar=lambda total: _Silent()),
    )
    wall = time.perf_counter() - start
    log = group.log if group is not None else None
    return {
        "geometry": geometry,
        "case": label,
        "mode": "one process" if group is None else mode,
        "population": b,
        "windows": compositor.num_windows,
        "steps": steps,
        "prunes": sum(record.pruned for record in result.history),
        "wall": wall,
        "rows_here": rows_here[0],
        "total_rows": result.stats.window_evals,
        "comm_seconds": dict(log.seconds) if log else {},
        "comm_bytes": dict(log.bytes) if log else {},
        "comm_calls": dict(log.calls) if log else {},
        "calls": calls if group is None else None,
    }


class _Silent:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, *a, **k):
        pass

    def set_postfix(self, *a, **k):
        pass


def _worker(args) -> None:
    import torch.distributed as dist

    from cdgs_gen import SearchGroup

    processes = int(os.environ.get("WORLD_SIZE", "1"))
    if processes > 1:
        dist.init_process_group("gloo")
    rank = dist.get_rank() if processes > 1 else 0
    rows = []
    for geometry in args.geometry:
        for case in CASES:
            group = SearchGroup(case[2]) if processes > 1 else None
            row = _run_case(geometry, case, args.steps, group)
            parts = group.objects(row, "collecting the benchmark rows") if group else [row]
            if rank == 0:
                rows.append({"processes": processes, "per_process": parts})
    if rank == 0:
        Path(args.worker_out).write_text(json.dumps(rows))


def _launch(processes: int, args, out: Path) -> list:
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(processes)]
    command += ["--master_addr", "127.0.0.1", "--master_port", str(_free_port()), "-m", MODULE]
    command += ["--worker-out", str(out), "--steps", str(args.steps), "--geometry", *args.geometry]
    env = {**os.environ, "OMP_NUM_THREADS": str(max(1, (os.cpu_count() or 1) // processes))}
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def _shares(calls: list[list[int]], mode: str, processes: int, population: int) -> int:
    """Rows the busiest of ``processes`` evaluates for these calls (the rule of SearchGroup.rows_to_evaluate)."""
    from cdgs_gen.parallel import _blocks

    counts = [0] * processes
    owner = {}
    for p, (a, b) in enumerate(_blocks(population, processes)):
        for r in range(a, b):
            owner[r] = p
    for call in calls:
        if mode == "windows":
            for p, (a, b) in enumerate(_blocks(len(call), processes)):
                counts[p] += b - a
        else:
            for r in call:
                counts[owner[r]] += 1
    return max(counts)


def _mb(nbytes: float, scale: float) -> float:
    return nbytes * scale / 1e6


def report(runs: list, window_ms: dict, latency_us: float, bandwidth_gbs: float) -> str:
    lines = []
    base = {(r["per_process"][0]["geometry"], r["per_process"][0]["case"]): r for r in runs if r["processes"] == 1}
    for (geometry, case), one in base.items():
        ref = one["per_process"][0]
        _, _, _, _, _, accounted = GEOMETRIES[geometry]
        scale = accounted / 4  # measured on fp32 tensors, accounted at fp16
        lines.append(
            f"\n### {geometry}: {case} (B = {ref['population']}, {ref['windows']} windows, {ref['steps']} steps)\n"
        )
        lines.append(
            "| processes | mode | wall s | speed-up | in collectives s (step / prune / final) | MB per step | "
            "MB per prune | MB final | rows busiest / total |"
        )
        lines.append("|---|---|---|---|---|---|---|---|---|")
        same = [r for r in runs if (r["per_process"][0]["geometry"], r["per_process"][0]["case"]) == (geometry, case)]
        for run in sorted(same, key=lambda r: r["processes"]):
            parts = run["per_process"]
            p0 = parts[0]
            wall = max(p["wall"] for p in parts)
            sec = {k: max(p["comm_seconds"].get(k, 0.0) for p in parts) for k in ("step", "prune", "final")}
            byt = {k: max(p["comm_bytes"].get(k, 0) for p in parts) for k in ("step", "prune", "final")}
            prunes = max(1, p0["prunes"])
            busiest = max(p["rows_here"] for p in parts)
            lines.append(
                f"| {run['processes']} | {p0['mode']} | {wall:.2f} | {ref['wall'] / wall:.2f} | "
                f"{sec['step']:.2f} / {sec['prune']:.2f} / {sec['final']:.2f} | "
                f"{_mb(byt['step'] / p0['steps'], scale):.2f} | "
                f"{_mb(byt['prune'] / prunes, scale) if p0['prunes'] else 0:.2f} | {_mb(byt['final'], scale):.2f} | "
                f"{busiest} / {p0['total_rows']} |"
            )
        # the GPU model, per process count
        t_w = window_ms[geometry] / 1e3
        lines.append(
            f"\nGPU model (t_window = {window_ms[geometry]:g} ms, latency {latency_us:g} us, bandwidth "
            f"{bandwidth_gbs:g} GB/s): predicted seconds and speed-up\n"
        )
        lines.append("| processes | rows busiest | compute s | communication s | total s | speed-up |")
        lines.append("|---|---|---|---|---|---|")
        measured = {r["processes"]: r for r in same}
        largest = max(measured)
        mode = CASES[[c[0] for c in CASES].index(case)][2]
        t1 = ref["total_rows"] * t_w
        if largest == 1:
            lines.append("(no process group was measured: run with --processes 1,2,4 for the communication model)")
            continue
        for processes in sorted(set(measured) | {8}):
            busiest = _shares(ref["calls"], mode, processes, ref["population"]) if processes > 1 else ref["total_rows"]
            if processes == 1:
                comm = 0.0
            else:
                src = measured.get(processes, measured[largest])
                parts = src["per_process"]
                calls = max(sum(p["comm_calls"].values()) for p in parts)
                nbytes = max(sum(p["comm_bytes"].values()) for p in parts) * scale
                if processes not in measured:  # an all-gather's received share grows as (P - 1) / P
                    n = src["processes"]
                    nbytes *= ((processes - 1) / processes) / ((n - 1) / n)
                comm = calls * latency_us / 1e6 + nbytes / (bandwidth_gbs * 1e9)
            total = busiest * t_w + comm
            lines.append(
                f"| {processes}{'' if processes in measured else ' (modelled)'} | {busiest} | {busiest * t_w:.1f} | "
                f"{comm:.3f} | {total:.1f} | {t1 / total:.2f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = benchmark_parser(__doc__)
    parser.add_argument("--processes", default="1,2,4")
    parser.add_argument("--steps", type=int, default=4, help="denoising steps (bytes are reported per step and prune)")
    parser.add_argument("--geometry", nargs="+", default=list(GEOMETRIES), choices=list(GEOMETRIES))
    parser.add_argument(
        "--window-ms",
        default=",".join(f"{k}={v:g}" for k, v in DEFAULT_WINDOW_MS.items()),
        help="assumed ms per window evaluation (CFG pair, fp16) per geometry, e.g. sd2-panorama=25",
    )
    parser.add_argument("--latency-us", type=float, default=30.0, help="assumed fixed cost of one collective")
    parser.add_argument("--bandwidth-gbs", type=float, default=100.0, help="assumed all-gather receive bandwidth")
    parser.add_argument("--out", type=Path, default=None, help="also write the runs as JSON here")
    parser.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker_out:
        _worker(args)
        return
    window_ms = dict(DEFAULT_WINDOW_MS)
    for item in args.window_ms.split(","):
        name, _, value = item.partition("=")
        if name not in GEOMETRIES:
            raise SystemExit(f"--window-ms: unknown geometry {name!r}; use {list(GEOMETRIES)}")
        window_ms[name] = float(value)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for processes in [int(p) for p in args.processes.split(",")]:
            print(f"running on {processes} process(es) ...", file=sys.stderr, flush=True)
            runs += _launch(processes, args, Path(tmp) / f"p{processes}.json")
    if args.out:
        args.out.write_text(json.dumps(runs))
    print(report(runs, window_ms, args.latency_us, args.bandwidth_gbs))


if __name__ == "__main__":
    main()
