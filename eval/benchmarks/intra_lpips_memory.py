"""Peak memory and time of Intra-LPIPS at a panorama size, with the pairs batched or all at once, in fresh processes.

    python -m cdgs_gen.eval.benchmarks.intra_lpips_memory [--height 512] [--width 3072] [--pair-batch none 4 1]

LPIPS-VGG with random weights (the same seed in every process, so the numbers must agree): the cost is the
network's, not the weights'. Prints the value, peak RSS and seconds per setting.
"""

from __future__ import annotations

import argparse
import subprocess
import sys

CHILD = """
import resource, sys, time, torch, lpips
from cdgs_gen.eval.functional.image import intra_lpips
chunk = None if sys.argv[1] == "none" else int(sys.argv[1])
torch.manual_seed(0)
net = lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False)
img = torch.rand(1, 3, int(sys.argv[2]), int(sys.argv[3]), generator=torch.Generator().manual_seed(0)) * 2 - 1
start = time.perf_counter()
value = float(intra_lpips(img, net, pair_batch=chunk))
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
print(f"{sys.argv[1]:>10} {value:>14.8f} {rss:>14.2f} {time.perf_counter() - start:>9.1f}")
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--height", type=int, default=512)
    parser.add_argument("--width", type=int, default=3072)
    parser.add_argument("--pair-batch", nargs="+", default=["none", "4", "1"])
    args = parser.parse_args(argv)
    print(f"Intra-LPIPS at {args.height}x{args.width} (512-px views), LPIPS-VGG random weights, CPU")
    print(f"{'pair_batch':>10} {'intra-LPIPS':>14} {'peak RSS GiB':>14} {'seconds':>9}")
    for chunk in args.pair_batch:
        cmd = [sys.executable, "-c", CHILD, chunk, str(args.height), str(args.width)]
        subprocess.run(cmd, check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
