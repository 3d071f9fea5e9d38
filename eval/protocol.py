"""Every metric on one fixed set of inputs, as a table beside the published protocol and the paper's numbers.

    python -m cdgs_gen.eval.protocol --weights-dir ~/cdgs-weights [--device cuda] [--out runs/protocol]
    python -m cdgs_gen.eval.protocol --allow-random-weights --metrics temporal_flickering   # a dry run

The inputs are made here, the same on every machine (no randomness beyond fixed seeds): two 512x2048 panoramas (one
scene across the width; four different scenes side by side) and four 49-frame 480x720 videos at 8 fps (still, a slow
pan, hard cuts between scenes, flicker). They are written under ``<out>/inputs`` as PNG and MP4 files with their
prompts, so the official SyncDiffusion and VBench scripts (commands printed below the table) can be run on the very
same files and their numbers set beside these. The paper's numbers are for its generated panoramas and videos, not for
these inputs: they show the scale each metric lives on.

What is printed (and written to ``<out>/protocol.md`` and ``protocol.json``): one row per metric with its protocol,
the value on each input, and the paper's range for the methods it compares.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

import numpy as np

PROMPT = "a mountain landscape at sunset"
PANORAMA_SIZE = (512, 2048)
VIDEO_SIZE, VIDEO_FRAMES, VIDEO_FPS = (480, 720), 49, 8

# metric -> (protocol, the paper's range over the methods of its table; None where the paper reports none)
PROTOCOLS = {
    "intra_lpips": ("SyncDiffusion: LPIPS-VGG, all pairs of 512-px views (stride 512), mean", "0.58-0.72"),
    "intra_style": ("SyncDiffusion: VGG-19 Gram style loss, all view pairs, SUM over pairs", "1.38e-2-2.96e-2"),
    "clip_score": (
        "SyncDiffusion: torchmetrics CLIPScore ViT-B/16, one random 512-px view (seed 2023)",
        "31.71-32.51",
    ),
    "subject_consistency": (
        "VBench: DINO ViT-B/16, consecutive and first-frame cosines, frame-pair weighted",
        "0.8951-0.9167",
    ),
    "background_consistency": ("VBench: CLIP ViT-B/32 (QuickGELU), the subject formula", None),
    "temporal_flickering": ("VBench: (255 - mean abs(f_t+1 - f_t)) / 255 on uint8 frames", "0.9689-0.9716"),
    "dynamic_degree": ("VBench: RAFT-large, ~8 fps, top-5% flow, VBench thresholds; share of moving videos", None),
    "aesthetic": ("VBench: LAION aesthetic V1 on CLIP ViT-L/14, /10, mean over frames", "0.5890-0.6012"),
    "imaging_quality": ("VBench: MUSIQ-SPAQ (pyiqa), longer side <= 512, /100", None),
    "overall_consistency": (
        "VBench: ViCLIP-L/14, 8 middle frames vs prompt, cosine",
        "0.2513-0.2613 (as 'prompt alignment')",
    ),
    "frame_clip_score": ("not VBench: x100 CLIP ViT-B/16 score per frame, mean", None),
}


def _scene(height: int, width: int, palette: int, phase: float) -> np.ndarray:
    """A smooth landscape: a vertical sky gradient and a mountain ridge; ``palette`` rotates the colour channels
    (and darkens every third one), ``phase`` moves the ridge."""
    y = np.linspace(0, 1, height)[:, None]
    x = np.linspace(0, 1, width)[None, :]
    ridge = 0.55 + 0.12 * np.sin(2 * math.pi * (3 * x + phase)) + 0.05 * np.sin(2 * math.pi * (11 * x + 2 * phase))
    sky = np.stack([0.95 - 0.5 * y, 0.6 - 0.3 * y, 0.35 + 0.5 * y], axis=-1) * np.ones_like(x)[..., None]
    ground = np.stack([0.25 + 0.1 * y, 0.22 + 0.15 * y, 0.3 - 0.1 * y], axis=-1) * np.ones_like(x)[..., None]
    image = np.where((y > ridge)[..., None], ground, sky)
    image = np.roll(image, palette % 3, axis=-1) * (1.0 - 0.3 * (palette // 3 % 2))
    return (np.clip(image, 0, 1) * 255).round().astype(np.uint8)


def make_inputs(folder: Path) -> Path:
    """Writes the fixed inputs and a ``manifest.jsonl`` (method = the input's name) under ``folder``."""
    import imageio.v3 as iio
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    h, w = PANORAMA_SIZE
    rows = []
    panoramas = {
        "one_scene": _scene(h, w, 0.0, 0.0),
        "four_scenes": np.concatenate([_scene(h, w // 4, k, 0.3 * k) for k in range(4)], axis=1),
    }
    (folder / "panorama").mkdir(exist_ok=True)
    for name, image in panoramas.items():
        Image.fromarray(image).save(folder / "panorama" / f"{name}.png")
        rows.append({"file": f"panorama/{name}.png", "prompt": PROMPT, "method": name})
    vh, vw = VIDEO_SIZE
    wide = _scene(vh, vw + 4 * VIDEO_FRAMES, 0.0, 0.0)
    rng = np.random.default_rng(2023)
    videos = {
        "still": np.stack([wide[:, :vw]] * VIDEO_FRAMES),
        "pan": np.stack([wide[:, 4 * t : 4 * t + vw] for t in range(VIDEO_FRAMES)]),
        "cuts": np.stack([_scene(vh, vw, 1 + t // 12, 0.3 * (t // 12)) for t in range(VIDEO_FRAMES)]),
        "flicker": np.stack(
            [np.clip(wide[:, :vw] * rng.uniform(0.6, 1.0), 0, 255).astype(np.uint8) for _ in range(VIDEO_FRAMES)]
        ),
    }
    (folder / "video").mkdir(exist_ok=True)
    prompts = {}
    for name, frames in videos.items():
        iio.imwrite(folder / "video" / f"{name}.mp4", frames, fps=VIDEO_FPS, codec="libx264", quality=10)
        rows.append({"file": f"video/{name}.mp4", "prompt": PROMPT, "method": name})
        prompts[f"{name}.mp4"] = PROMPT
    (folder / "video" / "prompts.json").write_text(json.dumps(prompts, indent=2))
    (folder / "manifest.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return folder


def official_commands(inputs: Path) -> list[str]:
    """The published implementations, run on the same files."""
    pano, video = inputs / "panorama", inputs / "video"
    return [
        f"SyncDiffusion (eval_code/): python eval_intra_lpips.py --data_dir {pano} --stride 512; "
        f"python eval_style_loss.py --data_dir {pano} --stride 512; python crop_panorama.py --data_dir {pano} "
        f"--save_dir crops && python eval_clip_score.py --data_dir crops --prompt '{PROMPT}'",
        "VBench: vbench evaluate --dimension <subject_consistency | background_consistency | temporal_flickering | "
        f"dynamic_degree | aesthetic_quality | imaging_quality | overall_consistency> --videos_path {video} "
        f"--mode custom_input --prompt_file {video / 'prompts.json'}",
    ]


def protocol_table(result: dict, metrics, random_weights: bool) -> tuple[str, dict]:
    by_method = result["summary"]["by_method"]
    inputs = list(by_method)
    table = {m: {i: by_method[i][m]["mean"] for i in inputs if m in by_method[i]} for m in metrics}
    lines = ["**RANDOM backbone weights: the values below mean nothing**", ""] if random_weights else []
    lines += [
        "| metric | protocol | " + " | ".join(inputs) + " | paper's range |",
        "|---|---|" + "---|" * len(inputs) + "---|",
    ]
    for metric in metrics:
        protocol, paper = PROTOCOLS[metric]
        cells = [f"{table[metric][i]:.4f}" if i in table[metric] else "" for i in inputs]
        lines.append(f"| {metric} | {protocol} | " + " | ".join(cells) + f" | {paper or '-'} |")
    return "\n".join(lines) + "\n", table


def main(argv: list[str] | None = None) -> int:
    from .evaluate import ALL_METRICS, EvalSettings, _OneLineParser, evaluate_folder

    parser = _OneLineParser(
        prog="python -m cdgs_gen.eval.protocol",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=Path("runs/protocol"))
    parser.add_argument("--metrics", nargs="+", default=list(ALL_METRICS), choices=list(ALL_METRICS))
    parser.add_argument(
        "--weights-dir", type=Path, default=None, help="directory of weight files (else $CDGS_EVAL_WEIGHTS)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--allow-random-weights", action="store_true", help="a dry run on random backbones")
    args = parser.parse_args(argv)
    if args.weights_dir is not None:
        os.environ["CDGS_EVAL_WEIGHTS"] = str(args.weights_dir)
    inputs = make_inputs(args.out / "inputs")
    settings = EvalSettings(
        metrics=tuple(args.metrics), allow_random_weights=args.allow_random_weights, device=args.device
    )
    from .backbones import MissingWeightsError

    try:
        result = evaluate_folder(inputs, args.out / "results", settings=settings)
    except (MissingWeightsError, ImportError, ValueError) as error:
        print(f"protocol: error: {error}", file=sys.stderr)
        return 2
    if not result["written"]:  # not process 0 of a distributed run
        return 0
    text, table = protocol_table(result, settings.metrics, args.allow_random_weights)
    commands = official_commands(inputs)
    text += "\nThe same inputs through the published code:\n\n" + "".join(f"- `{c}`\n" for c in commands)
    (args.out / "protocol.md").write_text(text)
    (args.out / "protocol.json").write_text(
        json.dumps({"random_weights": args.allow_random_weights, "values": table, "commands": commands}, indent=2)
    )
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
