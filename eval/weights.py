"""Every weight file a metric set needs, where it comes from and where it was looked for, all at once.

    cdgs-eval weights [--metrics ...] [--weights-dir DIR]

The loaders in :mod:`cdgs_gen.eval.backbones` find each backbone one at a time; a full run with nothing in place
would fail up to nine times. :func:`weight_report` checks them all without loading any (a file's presence, a hub
model's folder or its Hugging Face cache entry), and ``cdgs-eval`` refuses a run with every missing one named in one
line before any backbone loads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from . import backbones as bb


@dataclass(frozen=True)
class WeightSpec:
    """One backbone's weights: a file in ``--weights-dir`` (``kind="file"``), a Hugging Face model folder
    (``"hub"``: ``--weights-dir/<folder>`` or the Hugging Face cache) or an open_clip checkpoint (``"open_clip"``: a
    file in ``--weights-dir`` or open_clip's ``openai`` weights in the Hugging Face cache)."""

    what: str
    kind: str
    name: str  # the file name, the hub id, or the open_clip file name
    source: str  # where a user gets it
    cache_repo: str | None = None  # the Hugging Face repo the open_clip tag resolves to

    def folder_name(self) -> str:
        return self.name.split("/")[-1]

    def get_command(self) -> str:
        """A command that puts the weight where cdgs-eval looks: ``$CDGS_EVAL_WEIGHTS`` when it is set, else the
        torch hub's checkpoint folder (files) or the Hugging Face cache (models), both real folders."""
        target = os.environ.get(bb.WEIGHTS_ENV)
        if self.kind == "file":
            folder = target or str(bb.torch_hub_checkpoints())
            return f"mkdir -p {folder} && curl -L -o {folder}/{self.name} {self.source}"
        if self.kind == "hub":
            if target is None:
                return f"huggingface-cli download {self.name}"  # into the Hugging Face cache, where it is looked for
            return f"huggingface-cli download {self.name} --local-dir {target}/{self.folder_name()}"
        model = self.name.split("_")[2]
        return f"python -c \"import open_clip; open_clip.create_model_and_transforms('{model}', pretrained='openai')\""


WEIGHTS = {
    "lpips_vgg": WeightSpec("LPIPS-VGG backbone (torchvision VGG-16)", "file", bb.VGG16_FILE, bb.VGG16_URL),
    "vgg19": WeightSpec("Intra-Style-L backbone (torchvision VGG-19)", "file", bb.VGG19_FILE, bb.VGG19_URL),
    "hf_clip": WeightSpec(
        "CLIP ViT-B/16 (transformers)", "hub", bb.HF_CLIP_ID, f"https://huggingface.co/{bb.HF_CLIP_ID}"
    ),
    "dino": WeightSpec(
        "DINO ViT-B/16 (transformers)", "hub", bb.DINO_HUB_ID, f"https://huggingface.co/{bb.DINO_HUB_ID}"
    ),
    "raft": WeightSpec("RAFT-large (torchvision, C_T_V1)", "file", bb.RAFT_FILE, bb.RAFT_URL),
    "clip_b32": WeightSpec(
        "CLIP ViT-B-32 (open_clip, OpenAI weights)",
        "open_clip",
        "open_clip_ViT-B-32_openai.bin",
        "https://huggingface.co/timm/vit_base_patch32_clip_224.openai",
        "timm/vit_base_patch32_clip_224.openai",
    ),
    "clip_l14": WeightSpec(
        "CLIP ViT-L-14 (open_clip, OpenAI weights)",
        "open_clip",
        "open_clip_ViT-L-14_openai.bin",
        "https://huggingface.co/timm/vit_large_patch14_clip_224.openai",
        "timm/vit_large_patch14_clip_224.openai",
    ),
    "aesthetic_head": WeightSpec("LAION aesthetic predictor V1", "file", bb.AESTHETIC_FILE, bb.AESTHETIC_URL),
    "musiq": WeightSpec("MUSIQ (pyiqa, SPAQ)", "file", bb.MUSIQ_FILE, bb.MUSIQ_URL),
    "viclip": WeightSpec("ViCLIP-L/14 (InternVid-10M-FLT)", "file", bb.VICLIP_FILE, bb.VICLIP_URL),
}

METRIC_WEIGHTS = {
    "intra_lpips": ("lpips_vgg",),
    "intra_style": ("vgg19",),
    "clip_score": ("hf_clip",),
    "subject_consistency": ("dino",),
    "background_consistency": ("clip_b32",),
    "temporal_flickering": (),
    "dynamic_degree": ("raft",),
    "aesthetic": ("clip_l14", "aesthetic_head"),
    "imaging_quality": ("musiq",),
    "overall_consistency": ("viclip",),
    "frame_clip_score": ("hf_clip",),
}


def _hf_cached(repo: str, filename: str) -> str | None:
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:
        return None
    found = try_to_load_from_cache(repo, filename)
    return found if isinstance(found, str) else None


def locate(spec: WeightSpec) -> tuple[str | None, list[str]]:
    """(where it was found or None, every place looked)."""
    dirs = bb._search_dirs()
    if spec.kind == "file":
        places = [d / spec.name for d in dirs]
        return next((str(p) for p in places if p.is_file()), None), [str(p) for p in places]
    if spec.kind == "hub":
        folder = bb.local_model_dir(spec.name)
        places = [str(folder)] if folder is not None else []
        looked = [*places, f"Hugging Face cache: {spec.name}"]
        if folder is not None and folder.is_dir():
            return str(folder), looked
        cached = _hf_cached(spec.name, "config.json")
        return (f"Hugging Face cache ({cached})" if cached else None), looked
    places = [d / spec.name for d in dirs]
    found = next((str(p) for p in places if p.is_file()), None)
    looked = [*map(str, places), f"Hugging Face cache: {spec.cache_repo}"]
    if found is None:
        for filename in ("open_clip_model.safetensors", "open_clip_pytorch_model.bin"):
            cached = _hf_cached(spec.cache_repo, filename)
            if cached:
                found = f"Hugging Face cache ({cached})"
                break
    return found, looked


def weight_report(metrics) -> list[dict]:
    """One row per weight the metrics need (each once): metrics, what, name, found, looked, source, command."""
    rows: dict[str, dict] = {}
    for metric in metrics:
        for key in METRIC_WEIGHTS[metric]:
            if key in rows:
                rows[key]["metrics"].append(metric)
                continue
            spec = WEIGHTS[key]
            found, looked = locate(spec)
            rows[key] = dict(
                key=key,
                metrics=[metric],
                what=spec.what,
                name=spec.name,
                found=found,
                looked=looked,
                source=spec.source,
                command=spec.get_command(),
            )
    return list(rows.values())


def missing_weights_message(metrics) -> str | None:
    """One line naming every missing weight of ``metrics`` (None when all are in place)."""
    missing = [r for r in weight_report(metrics) if r["found"] is None]
    if not missing:
        return None
    names = "; ".join(f"{r['name']} ({r['what']}, for {', '.join(r['metrics'])}; from {r['source']})" for r in missing)
    here = os.environ.get(bb.WEIGHTS_ENV)
    where = f"--weights-dir {here}" if here else "--weights-dir DIR (or $" + bb.WEIGHTS_ENV + ")"
    return (
        f"{len(missing)} weight{'s' if len(missing) > 1 else ''} missing: {names}. Put them in {where}; "
        f"`cdgs-eval weights --metrics {' '.join(metrics)}` lists where each comes from and where it was looked for."
    )


def format_report(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        state = f"found: {r['found']}" if r["found"] else "MISSING"
        lines.append(f"{r['name']}  [{', '.join(r['metrics'])}]  {r['what']}")
        lines.append(f"  {state}")
        if not r["found"]:
            lines.append("  looked in: " + "; ".join(r["looked"]))
            lines.append(f"  from: {r['source']}")
            lines.append(f"  get it: {r['command']}")
    missing = sum(r["found"] is None for r in rows)
    lines.append(f"{len(rows) - missing} of {len(rows)} in place" + (f"; {missing} missing." if missing else "."))
    return "\n".join(lines)
