"""One CDGS panorama on several processes: its candidates dealt between them (``parallel="candidates"``).

    accelerate launch --multi_gpu --num_processes 2 examples/parallel_panorama.py      # demo model, CPU, offline
    accelerate launch --multi_gpu --num_processes 8 examples/parallel_panorama.py \
        --model stabilityai/stable-diffusion-2-base --candidates 16

Every process runs this same script: the same call, the same seeds (one generator per candidate). Process 0 gets
the decoded panorama and saves it; the others did their share of the search. On the demo model the file is bit for
bit the one a single process writes (``python examples/parallel_panorama.py``).
"""

import argparse

import torch

from cdgs_gen import join_process_group

parser = argparse.ArgumentParser()
parser.add_argument("--model", default=None, help="a hub id or folder (default: the bundled demo model)")
parser.add_argument("--candidates", type=int, default=8)
parser.add_argument("--out", default="panorama_parallel.png")
args = parser.parse_args()

device = "cuda" if torch.cuda.is_available() and args.model else "cpu"
rank, world, device = join_process_group(device)  # the launcher's group: NCCL on GPUs, gloo on the CPU
if args.model is None:
    from cdgs_gen.synthetic import load_demo_panorama

    pipe, size = load_demo_panorama(), dict(height=64, width=512, guidance_scale=1.0)
else:
    from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline

    pipe = CDGSPanoramaPipeline.from_pretrained(args.model, torch_dtype=torch.float16).to(device)
    size = dict(height=512, width=4608)
if rank != 0:
    pipe.set_progress_bar_config(disable=True)
out = pipe(
    "a wide landscape panorama",
    num_candidates=args.candidates,
    generator=[torch.Generator().manual_seed(k) for k in range(args.candidates)],
    parallel="candidates" if world > 1 else None,
    **size,
)
if rank == 0:
    out.images[0].save(args.out)
    print(f"{world} process(es): saved {args.out}; score {out.scores[0].tolist()}; NFE {out.window_evaluations}")
