"""``cdgs-eval``: the paper's panorama and video metrics over a folder of outputs.

    cdgs-eval runs/pano                      # panoramas (PNG/JPEG) and videos (MP4/GIF) under runs/pano
    cdgs-eval runs/pano --metrics intra_lpips clip_score --crop 512 --style-aggregation mean

What is read: ``manifest.jsonl`` in the folder when present (one JSON object a line with ``file`` relative to the
folder, ``prompt`` and ``method``; the batch CLI writes it), otherwise every image and video below the folder, the
method taken from the first sub-folder (``runs/pano/cdgs/x.png`` -> ``cdgs``) and the prompt from a ``<stem>.txt``
beside the file. Files are grouped by method and prompt.

What is written (in ``--out``, default the folder): ``results.json`` (settings, per-file values, per-method mean /
std / count), ``results.csv`` (per file), ``results.md`` (a table of mean +- std per method, like the paper's),
``fig_<metric>.png`` (a bar per method) and ``strip.png`` (each method's first panorama, or first video's frames,
side by side). Backbones need real weights (see :mod:`cdgs_gen.eval.backbones`); ``--allow-random-weights`` runs on
random ones for a dry run, and every output then says so.
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from cdgs_gen.apps.manifest import MANIFEST, read_manifest

from .backbones import MissingWeightsError
from .functional.image import STYLE_AGGREGATIONS
from .functional.video import IMAGING_QUALITY_MODES
from .image import IntraLPIPS, IntraStyleLoss, PanoramaCLIPScore
from .media import load_image, load_video, video_fps  # noqa: F401  (re-exported)
from .report import METRIC_LABELS, summarise, write_outputs  # noqa: F401  (METRIC_LABELS: re-exported)
from .video import (
    AestheticQuality,
    BackgroundConsistency,
    DynamicDegree,
    FrameCLIPScore,
    ImagingQuality,
    OverallConsistency,
    SubjectConsistency,
    TemporalFlickering,
)
from .views import check_panorama_sizes, check_video_sizes, fit_views, image_size

IMAGE_EXTS = {".png", ".jpg", ".jpeg", ".webp"}
VIDEO_EXTS = {".mp4", ".gif", ".webm", ".mov", ".avi"}
PANORAMA_METRICS = ("intra_lpips", "intra_style", "clip_score")
VIDEO_METRICS = (
    "subject_consistency",
    "background_consistency",
    "temporal_flickering",
    "dynamic_degree",
    "aesthetic",
    "imaging_quality",
    "overall_consistency",
    "frame_clip_score",
)
ALL_METRICS = PANORAMA_METRICS + VIDEO_METRICS
NEEDS_PROMPT = {"clip_score", "overall_consistency", "frame_clip_score"}


@dataclass
class Item:
    path: Path
    kind: str  # "panorama" or "video"
    method: str
    prompt: str | None


@dataclass
class EvalSettings:
    metrics: tuple[str, ...] = ALL_METRICS
    crop: int | None = None  # None: views as high as the panoramas (SyncDiffusion: 512 on its 512-px panoramas)
    stride: int | None = None  # None: one view
    style_aggregation: str = "sum"
    clip_views: str = "random"
    clip_seed: int = 2023
    imaging_quality_mode: str = "longer"
    allow_random_weights: bool = False
    device: str = "cpu"


def discover(root: Path) -> list[Item]:
    """The items to evaluate, from ``manifest.jsonl`` or the folder layout (see the module doc)."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"`folder` {str(root)!r} is not a directory.")
    manifest = root / MANIFEST
    items = []
    if manifest.is_file():
        for n, row in read_manifest(root, with_lines=True):  # torn lines skipped, an item listed twice once
            path = (root / row["file"]).resolve()
            if root.resolve() not in path.parents:
                raise ValueError(f"{manifest}:{n}: file {row['file']!r} is outside the folder {root}.")
            if not path.exists():
                raise ValueError(f"{manifest}:{n}: file {row['file']!r} is missing from {root}.")
            if not path.is_file():
                raise ValueError(f"{manifest}:{n}: file {row['file']!r} in {root} is not a regular file.")
            items.append(Item(path, _kind(path), str(row.get("method", "default")), row.get("prompt")))
    else:
        for path in sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_EXTS | VIDEO_EXTS):
            if path.name.startswith(("fig_", "strip")) and path.parent == root:
                continue  # our own figures
            rel = path.relative_to(root)
            method = rel.parts[0] if len(rel.parts) > 1 else "default"
            sidecar = path.with_suffix(".txt")
            prompt = sidecar.read_text().strip() if sidecar.is_file() else None
            items.append(Item(path, _kind(path), method, prompt))
    if not items:
        raise ValueError(f"no images or videos found under {root} (looked for {sorted(IMAGE_EXTS | VIDEO_EXTS)}).")
    for item in items:  # a corrupt or truncated image is named (by load_image) before any backbone loads
        if item.kind == "panorama":
            load_image(item.path)
    return items


def _kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in IMAGE_EXTS:
        return "panorama"
    if suffix in VIDEO_EXTS:
        return "video"
    raise ValueError(f"{path}: not an image or video ({suffix}).")


def build_backbones(metrics, allow_random_weights: bool, device: str) -> dict:
    """Real-weight backbones for the requested metrics, or same-architecture random ones when explicitly allowed
    (seeded, so every process of a distributed dry run builds the same ones)."""
    from . import backbones as bb

    wanted, out = set(metrics), {}
    random_ok = allow_random_weights
    if random_ok:
        torch.manual_seed(0)

    def clip(name):
        if not random_ok:
            return bb.load_clip(name)
        import open_clip

        return bb.ClipBackbone(open_clip.create_model(name, pretrained=None).eval(), open_clip.get_tokenizer(name))

    if "intra_lpips" in wanted:
        if random_ok:
            import lpips

            out["lpips"] = lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False).eval()
        else:
            out["lpips"] = bb.load_lpips_vgg()
    if "intra_style" in wanted:
        if random_ok:
            from torchvision.models import vgg19

            out["style"] = bb.StyleFeatures(vgg19().features).eval()
        else:
            out["style"] = bb.load_vgg19_style()
    if wanted & {"clip_score", "frame_clip_score"}:
        out["clip"] = bb.random_hf_clip() if random_ok else bb.load_hf_clip()
    if "dynamic_degree" in wanted:
        if random_ok:
            from torchvision.models.optical_flow import raft_large

            out["raft"] = raft_large(weights=None).eval()
        else:
            out["raft"] = bb.load_raft()
    if "background_consistency" in wanted:
        out["clip_b32"] = clip("ViT-B-32")
    if "aesthetic" in wanted:
        out["clip_l14"] = clip("ViT-L-14")
        out["aesthetic_head"] = torch.nn.Linear(768, 1).eval() if random_ok else bb.load_aesthetic_head()
    if "imaging_quality" in wanted:
        out["musiq"] = bb.random_musiq() if random_ok else bb.load_musiq()
    if "overall_consistency" in wanted:
        if random_ok:
            from .viclip import ViCLIP

            out["viclip"] = ViCLIP().eval()
        else:
            out["viclip"] = bb.load_viclip()
    if "subject_consistency" in wanted:
        if random_ok:
            from transformers import ViTConfig, ViTModel

            out["dino"] = bb.ViTCLSFeatures(ViTModel(ViTConfig(), add_pooling_layer=False)).eval()
        else:
            out["dino"] = bb.load_dino()
    for value in out.values():
        value.to(device)
        bb.check_backbone(value, allow_random_weights, type(value).__name__)
    return out


def build_metrics(metrics, backbones: dict, settings: EvalSettings, generator: np.random.RandomState) -> dict:
    """One torchmetrics object per metric name, on the given (shared) backbones. The CLIP-score crops of every method
    come from the one ``generator`` stream, over the files in order, as SyncDiffusion seeds it once."""
    random_ok = settings.allow_random_weights
    factories = {
        "intra_lpips": lambda: IntraLPIPS(
            backbones["lpips"], settings.crop, settings.stride, allow_random_weights=random_ok
        ),
        "intra_style": lambda: IntraStyleLoss(
            backbones["style"],
            settings.crop,
            settings.stride,
            settings.style_aggregation,
            allow_random_weights=random_ok,
        ),
        "clip_score": lambda: PanoramaCLIPScore(
            backbones["clip"],
            settings.crop,
            settings.clip_views,
            settings.clip_seed,
            generator=generator,
            allow_random_weights=random_ok,
            sync_crops=False,  # evaluate_items keeps the stream itself: it skips every other process's file
        ),
        "subject_consistency": lambda: SubjectConsistency(backbones["dino"], allow_random_weights=random_ok),
        "background_consistency": lambda: BackgroundConsistency(backbones["clip_b32"], allow_random_weights=random_ok),
        "temporal_flickering": TemporalFlickering,
        "dynamic_degree": lambda: DynamicDegree(backbones["raft"], allow_random_weights=random_ok),
        "aesthetic": lambda: AestheticQuality(
            backbones["clip_l14"], backbones["aesthetic_head"], allow_random_weights=random_ok
        ),
        "imaging_quality": lambda: ImagingQuality(
            backbones["musiq"], settings.imaging_quality_mode, allow_random_weights=random_ok
        ),
        "overall_consistency": lambda: OverallConsistency(backbones["viclip"], allow_random_weights=random_ok),
        "frame_clip_score": lambda: FrameCLIPScore(backbones["clip"], allow_random_weights=random_ok),
    }
    return {name: factories[name]().to(settings.device) for name in metrics}


def _applies(metric: str, item: Item) -> bool:
    kinds = PANORAMA_METRICS if item.kind == "panorama" else VIDEO_METRICS
    return metric in kinds and (metric not in NEEDS_PROMPT or bool(item.prompt))


def evaluate_items(
    items: list[Item], metrics: dict, settings: EvalSettings, rank: int = 0, world_size: int = 1
) -> list[dict]:
    """Per-file metric values (a metric that does not apply to a file, or lacks its prompt, is absent), for the files
    of this process (every ``world_size``-th from ``rank``). ``metrics``: method -> name -> torchmetrics object; each
    file's value is the object's ``forward`` (the batch value), which also adds the file to the method's state."""
    rows = []
    mine = [(i, item) for i, item in enumerate(items) if i % world_size == rank]
    # closed on every path: an error (a one-frame video) is printed on its own line, not glued to the bar
    with tqdm(total=len(mine), desc="cdgs-eval", unit="file", disable=rank > 0) as progress:
        for index, item in enumerate(items):
            _evaluate_item(index, item, metrics, settings, rank, world_size, rows, progress)
    return rows


def _evaluate_item(index, item, metrics, settings, rank, world_size, rows, progress) -> None:
    """One file of :func:`evaluate_items`: its row appended to ``rows`` (another process's file only keeps the CLIP
    crop stream in step)."""
    device = settings.device
    wanted = [m for m in metrics[item.method] if _applies(m, item)]
    if index % world_size != rank:
        if "clip_score" in wanted:  # stay on the single-process crop stream
            metrics[item.method]["clip_score"].skip(*image_size(item.path))
        return
    row = {"index": index, "file": str(item.path), "kind": item.kind, "method": item.method, "prompt": item.prompt}
    if item.kind == "panorama":
        image = load_image(item.path)[None].to(device)
        for name in wanted:
            metric = metrics[item.method][name]
            row[name] = float(metric(image, [item.prompt]) if name in NEEDS_PROMPT else metric(image * 2 - 1))
    else:
        video = load_video(item.path).to(device)
        row["frames"] = int(video.shape[0])
        for name in wanted:
            metric = metrics[item.method][name]
            if name in NEEDS_PROMPT:
                value = metric(video, item.prompt)
            elif name == "dynamic_degree":
                value = metric(video, video_fps(item.path))
            else:
                value = metric(video)
            row[name] = float(value)
    rows.append(row)
    progress.update()


def init_distributed(device: str) -> tuple[int, int, str]:
    """(rank, world size, device) of this process: :func:`cdgs_gen.join_process_group` (the launcher's group, if
    any)."""
    from cdgs_gen.parallel import join_process_group

    return join_process_group(device)


def _gather_rows(rows: list[dict], world_size: int) -> list[dict]:
    if world_size == 1:
        return rows
    import torch.distributed as dist

    gathered: list = [None] * world_size
    dist.all_gather_object(gathered, rows)
    return sorted((row for part in gathered for row in part), key=lambda row: row["index"])


def evaluate_folder(folder, out=None, backbones: dict | None = None, settings: EvalSettings | None = None) -> dict:
    """Discovers, evaluates and writes everything; returns the summary. Injected ``backbones`` skip loading.

    Under torch.distributed (``accelerate launch -m cdgs_gen.eval.evaluate ...``) each process evaluates every
    world-size-th file, the metrics' states are reduced across processes for the means, the per-file rows are gathered,
    and process 0 writes the outputs: the same numbers as one process."""
    settings = settings or EvalSettings()
    unknown = [m for m in settings.metrics if m not in ALL_METRICS]
    if unknown:
        raise ValueError(f"unknown metrics {unknown}; choose from {ALL_METRICS}.")
    if settings.style_aggregation not in STYLE_AGGREGATIONS:
        raise ValueError(
            f"`style_aggregation` must be one of {STYLE_AGGREGATIONS}, got {settings.style_aggregation!r}."
        )
    if settings.imaging_quality_mode not in IMAGING_QUALITY_MODES:
        raise ValueError(
            f"`imaging_quality_mode` must be one of {IMAGING_QUALITY_MODES}, got {settings.imaging_quality_mode!r}."
        )
    items = discover(Path(folder))
    kinds = {i.kind for i in items}
    settings.metrics = tuple(
        m
        for m in settings.metrics
        if (m in PANORAMA_METRICS and "panorama" in kinds) or (m in VIDEO_METRICS and "video" in kinds)
    )
    given = fit_views(items, settings)
    check_panorama_sizes(items, settings, given)
    check_video_sizes(items, settings)
    rank, world_size, settings.device = init_distributed(settings.device)
    if backbones is None:
        if not settings.allow_random_weights:  # every missing weight named at once, before any loads
            from .backbones import MissingWeightsError
            from .weights import missing_weights_message

            message = missing_weights_message(settings.metrics)
            if message is not None:
                raise MissingWeightsError(message)
        backbones = build_backbones(settings.metrics, settings.allow_random_weights, settings.device)
    else:
        from .backbones import check_backbone

        for name, module in backbones.items():
            check_backbone(module, settings.allow_random_weights, name)
    from .functional.image import crop_stream

    generator = crop_stream(settings.clip_seed)
    methods = list(dict.fromkeys(item.method for item in items))
    metrics = {method: build_metrics(settings.metrics, backbones, settings, generator) for method in methods}
    rows = _gather_rows(evaluate_items(items, metrics, settings, rank, world_size), world_size)
    # compute() reduces each state over the processes: every process calls it, in the same order, for the same
    # (method, metric) pairs, those that apply to at least one file of the method
    means: dict = defaultdict(dict)
    for method in methods:
        for name, metric in metrics[method].items():
            if any(item.method == method and _applies(name, item) for item in items):
                with warnings.catch_warnings():  # a process with no file of this method has nothing to add
                    warnings.filterwarnings("ignore", message=".*compute.*called before the ``update``")
                    means[method][name] = float(metric.compute())
    summary = summarise(rows, settings.metrics, means)
    written = write_outputs(Path(out or folder), items, rows, summary, settings) if rank == 0 else []
    return {"summary": summary, "written": [str(p) for p in written], "rows": rows}


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (``cdgs-eval: error: ...``, exit 2)."""

    def error(self, message):
        self.exit(2, f"cdgs-eval: error: {message}\n")


def weights_main(argv: list[str] | None = None) -> int:
    """``cdgs-eval weights``: every weight the chosen metrics need, where it was found, how to get it."""
    from . import backbones as bb
    from .weights import format_report, weight_report

    parser = _OneLineParser(
        prog="cdgs-eval weights",
        description="Every backbone weight the chosen metrics need: where it was found, or where it comes from and "
        "the command that puts it where cdgs-eval looks. Exit code 1 while any is missing.",
    )
    parser.add_argument("--metrics", nargs="+", default=list(ALL_METRICS), choices=list(ALL_METRICS))
    parser.add_argument(
        "--weights-dir", type=Path, default=None, help="directory of weight files (else $CDGS_EVAL_WEIGHTS)"
    )
    args = parser.parse_args(argv)
    if args.weights_dir is not None:
        os.environ[bb.WEIGHTS_ENV] = str(args.weights_dir)
    rows = weight_report(args.metrics)
    print(format_report(rows))
    return 0 if all(r["found"] for r in rows) else 1


DESCRIPTION = """\
The paper's panorama metrics (Intra-LPIPS, Intra-Style-L, Mean-CLIP-S) and VBench-style video metrics over a folder
of outputs, with a table per method.

  cdgs-eval runs/pano                                  # every panorama and video under runs/pano
  cdgs-eval runs/pano --metrics intra_lpips clip_score --style-aggregation mean
  cdgs-eval weights                                    # the weights each metric needs: where found, how to get them

Reads manifest.jsonl when the folder has one (cdgs-gen writes it), else every image and video below the folder
(the method from the first sub-folder, the prompt from a <stem>.txt beside the file). Writes results.json,
results.csv, results.md, a figure per metric and strip.png into --out (default: the folder). Panorama views are as
high as the panoramas unless --crop / --stride say otherwise (SyncDiffusion: 512-px views of 512-px panoramas).
The backbones need their real weights ('cdgs-eval weights' lists them); --allow-random-weights is a dry run."""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["weights"]:  # every weight a metric set needs (a folder named weights: cdgs-eval ./weights)
        return weights_main(argv[1:])
    parser = _OneLineParser(
        prog="cdgs-eval", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("folder", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="where to write the results (default: the folder)")
    parser.add_argument("--metrics", nargs="+", default=list(ALL_METRICS), choices=list(ALL_METRICS))
    parser.add_argument(
        "--crop", type=int, default=None, help="view size in px (default: the panoramas' height; SyncDiffusion 512)"
    )
    parser.add_argument("--stride", type=int, default=None, help="view stride in px (default: the view size)")
    parser.add_argument("--style-aggregation", choices=STYLE_AGGREGATIONS, default="sum")
    parser.add_argument("--clip-views", choices=("random", "all"), default="random")
    parser.add_argument("--clip-seed", type=int, default=2023)
    parser.add_argument(
        "--imaging-quality-mode",
        choices=IMAGING_QUALITY_MODES,
        default="longer",
        help="VBench's imaging_quality_preprocessing_mode (default 'longer', as VBench's evaluate.py)",
    )
    parser.add_argument(
        "--weights-dir", type=Path, default=None, help="directory of weight files (else $CDGS_EVAL_WEIGHTS)"
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--allow-random-weights", action="store_true", help="dry run on random backbones (outputs are marked as such)"
    )
    args = parser.parse_args(argv)
    if args.weights_dir is not None:
        os.environ["CDGS_EVAL_WEIGHTS"] = str(args.weights_dir)
    settings = EvalSettings(
        metrics=tuple(args.metrics),
        crop=args.crop,
        stride=args.stride,
        style_aggregation=args.style_aggregation,
        clip_views=args.clip_views,
        clip_seed=args.clip_seed,
        imaging_quality_mode=args.imaging_quality_mode,
        allow_random_weights=args.allow_random_weights,
        device=args.device,
    )
    from cdgs_gen.parallel import leave_process_group

    try:
        result = evaluate_folder(args.folder, args.out, settings=settings)
    except (MissingWeightsError, ValueError) as error:
        leave_process_group(wait=False)
        print(f"cdgs-eval: error: {error}", file=sys.stderr)
        return 2
    except BaseException:
        leave_process_group(wait=False)
        raise
    leave_process_group()  # every process waits until process 0 has written, then all leave together
    if not result["written"]:  # not process 0 of a distributed run: process 0 prints and writes
        return 0
    if settings.allow_random_weights:
        print("RANDOM backbone weights (--allow-random-weights): the numbers below mean nothing.")
    for method, stats in result["summary"]["by_method"].items():
        print(method + ": " + ", ".join(f"{k}={v['mean']:.4f}±{v['std']:.4f}" for k, v in stats.items()))
    print("wrote: " + ", ".join(Path(p).name for p in result["written"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
