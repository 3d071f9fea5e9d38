"""What ``cdgs-eval`` writes: the per-method summary, ``results.json`` / ``.csv`` / ``.md``, a bar chart per metric and
a strip of each method's first output."""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from .media import load_image, load_video


def summarise(rows: list[dict], metrics, means: dict | None = None) -> dict:
    """method -> metric -> {mean, std, n}, and method -> prompt -> metric -> mean. ``means`` (method -> metric ->
    value, from the metrics' ``compute()``: VBench's weighting, reduced over every process) gives the means; without
    it they are the plain mean of the per-file values. std is over the per-file values."""
    by_method: dict = defaultdict(lambda: defaultdict(list))
    by_prompt: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(list)))
    for row in rows:
        for metric in metrics:
            if metric in row:
                by_method[row["method"]][metric].append(row[metric])
                by_prompt[row["method"]][row["prompt"] or ""][metric].append(row[metric])

    def stats(method, metric, values):
        mean = means[method][metric] if means is not None else float(np.mean(values))
        std = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
        return {"mean": float(mean), "std": std, "n": len(values)}

    methods = {m: {k: stats(m, k, v) for k, v in d.items()} for m, d in by_method.items()}
    prompts = {
        m: {p: {k: float(np.mean(v)) for k, v in d.items()} for p, d in pd.items()} for m, pd in by_prompt.items()
    }
    return {"by_method": methods, "by_prompt": prompts}


METRIC_LABELS = {
    "intra_lpips": "Intra-LPIPS (lower better)",
    "intra_style": "Intra-Style-L (lower better)",
    "clip_score": "Mean-CLIP-S (higher better)",
    "subject_consistency": "Subject consistency (higher better)",
    "background_consistency": "Background consistency, CLIP ViT-B/32 (higher better)",
    "temporal_flickering": "Temporal flickering (higher better)",
    "dynamic_degree": "Dynamic degree, share of moving videos (RAFT)",
    "aesthetic": "Aesthetic quality (higher better)",
    "imaging_quality": "Imaging quality, MUSIQ-SPAQ / 100 (higher better)",
    "overall_consistency": "Overall consistency, ViCLIP cosine (higher better)",
    "frame_clip_score": "Frame CLIP score x100, ViT-B/16 per frame (not VBench's ViCLIP; higher better)",
}


def write_outputs(out: Path, items, rows, summary, settings) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    metrics = [m for m in settings.metrics if any(m in r for r in rows)]
    notes = {
        "intra_style": f"{settings.style_aggregation} over view pairs"
        + (
            " (SyncDiffusion's published aggregation: grows with the pair count)"
            if settings.style_aggregation == "sum"
            else " (mean over pairs)"
        ),
        "clip_score": f"x100 cosine, clamped at 0, {settings.clip_views} {settings.crop}-px view(s), seed "
        f"{settings.clip_seed}",
        "views": f"{settings.crop}-px views at stride {settings.stride}",
    }
    if settings.allow_random_weights:
        notes["WARNING"] = "computed on RANDOM backbone weights: not comparable with any published number"
    payload = {
        "settings": dict(settings.__dict__),
        "notes": notes,
        "files": rows,
        "summary": summary,
    }
    written = [out / "results.json", out / "results.csv", out / "results.md"]
    written[0].write_text(json.dumps(payload, indent=2))
    with written[1].open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["file", "kind", "method", "prompt", *metrics])
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k, "") for k in writer.fieldnames})
    lines = []
    if settings.allow_random_weights:
        lines += [f"**{notes['WARNING']}**", ""]
    lines += ["| method | " + " | ".join(METRIC_LABELS[m] for m in metrics) + " |", "|---|" + "---|" * len(metrics)]
    for method, stats in summary["by_method"].items():
        cells = [
            f"{stats[m]['mean']:.4f} ± {stats[m]['std']:.4f} (n={stats[m]['n']})" if m in stats else "–"
            for m in metrics
        ]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    lines += ["", *[f"- {k}: {v}" for k, v in notes.items()]]
    written[2].write_text("\n".join(lines) + "\n")
    written += _figures(out, items, summary, metrics, settings)
    return written


def _figures(out: Path, items, summary, metrics, settings) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    methods = list(summary["by_method"])
    for metric in metrics:
        present = [m for m in methods if metric in summary["by_method"][m]]
        means = [summary["by_method"][m][metric]["mean"] for m in present]
        stds = [summary["by_method"][m][metric]["std"] for m in present]
        fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(present), 3.2))
        ax.bar(present, means, yerr=stds, capsize=4, color=[f"C{i}" for i in range(len(present))])
        ax.set_title(
            METRIC_LABELS[metric] + (" [RANDOM WEIGHTS]" if settings.allow_random_weights else ""), fontsize=9
        )
        fig.tight_layout()
        path = out / f"fig_{metric}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    firsts = {}
    for item in items:  # each method's first panorama and first video
        firsts.setdefault((item.method, item.kind), item)
    fig, axes = plt.subplots(len(firsts), 1, figsize=(10, 1.6 * len(firsts) + 0.4), squeeze=False)
    for ax, ((method, _), item) in zip(axes[:, 0], sorted(firsts.items(), key=lambda kv: (kv[0][1], kv[0][0]))):
        if item.kind == "panorama":
            picture = load_image(item.path).permute(1, 2, 0).numpy()
        else:
            video = load_video(item.path)
            idx = np.linspace(0, len(video) - 1, min(8, len(video))).round().astype(int)
            picture = torch.cat(list(video[idx]), dim=-1).permute(1, 2, 0).numpy()
        ax.imshow(picture)
        ax.set_title(f"{method}: {item.path.name}", fontsize=8, loc="left")
        ax.axis("off")
    fig.tight_layout()
    path = out / "strip.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return [*written, path]
