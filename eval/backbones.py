"""Backbones for the metrics: real weights from a local file, a directory in an environment variable, or the
Hugging Face / torch cache — never downloaded silently, never random unless the caller says so.

Every loader here tags what it loads as pretrained. A metric given a backbone that is not tagged refuses to run
unless it was built with ``allow_random_weights=True`` (tests and cost benchmarks do that explicitly), so a number
computed on random weights cannot pass for a real one.

Where weights are looked for, in order: the ``path`` argument; ``$CDGS_EVAL_WEIGHTS/<file name>``; the torch hub
checkpoint cache (``$TORCH_HOME/hub/checkpoints``); for hub models, the Hugging Face cache (offline).
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path

import torch
from torch import nn

WEIGHTS_ENV = "CDGS_EVAL_WEIGHTS"
_PRETRAINED_FLAG = "_cdgs_pretrained"


class MissingWeightsError(FileNotFoundError):
    """A backbone's weights are not on this machine; the message says which file, where to put it, where from."""


def mark_pretrained(module):
    """Tags a backbone as carrying real (published) weights."""
    setattr(module, _PRETRAINED_FLAG, True)
    return module


def is_pretrained(module) -> bool:
    return bool(getattr(module, _PRETRAINED_FLAG, False))


def check_backbone(module, allow_random_weights: bool, what: str) -> None:
    """Refuses an untagged backbone unless random weights were explicitly allowed."""
    if not is_pretrained(module) and not allow_random_weights:
        raise ValueError(
            f"the {what} backbone given is not marked as pretrained (cdgs_gen.eval.backbones.mark_pretrained); a "
            "metric on random weights is meaningless, so pass `allow_random_weights=True` if that is what you want "
            "(tests, cost benchmarks), or load real weights with the loaders in cdgs_gen.eval.backbones."
        )


def resolve_backbone(backbone, default_loader, allow_random_weights: bool, what: str):
    """A module, a zero-argument factory, or None (the default loader); checked for real weights."""
    if backbone is None:
        backbone = default_loader()
    elif not isinstance(backbone, nn.Module) and callable(backbone) and not hasattr(backbone, "encode_image"):
        backbone = backbone()
    check_backbone(backbone, allow_random_weights, what)
    return backbone


def torch_hub_checkpoints() -> Path:
    """The torch hub's checkpoint folder ($TORCH_HOME/hub/checkpoints), where torchvision's weights are looked for."""
    return Path(os.environ.get("TORCH_HOME", Path.home() / ".cache" / "torch")) / "hub" / "checkpoints"


def _search_dirs() -> list[Path]:
    dirs = []
    if os.environ.get(WEIGHTS_ENV):
        dirs.append(Path(os.environ[WEIGHTS_ENV]))
    dirs.append(torch_hub_checkpoints())
    return dirs


def local_model_dir(repo_id: str) -> Path | None:
    """Where ``--weights-dir`` ($CDGS_EVAL_WEIGHTS) holds a Hugging Face model: ``<dir>/<repo name>`` (e.g.
    ``clip-vit-base-patch16``, as ``huggingface-cli download <repo> --local-dir <dir>/<repo name>`` writes it)."""
    root = os.environ.get(WEIGHTS_ENV)
    return Path(root) / repo_id.split("/")[-1] if root else None


def _hub_source(model_id_or_path: str) -> str:
    """The folder to load a hub model from: ``--weights-dir``'s copy when the default id is asked and it is there."""
    folder = (
        local_model_dir(model_id_or_path) if "/" in model_id_or_path and not Path(model_id_or_path).exists() else None
    )
    return str(folder) if folder is not None and folder.is_dir() else model_id_or_path


def _hub_missing(what: str, model_id_or_path: str, repo_id: str) -> str:
    folder = local_model_dir(repo_id)
    here = f"{folder}" if folder is not None else f"--weights-dir/{repo_id.split('/')[-1]}"
    return (
        f"{what}: {model_id_or_path!r} is not in --weights-dir ({here}) or the Hugging Face cache. Get it with "
        f"`huggingface-cli download {repo_id} --local-dir <--weights-dir>/{repo_id.split('/')[-1]}`, or pass a local "
        f"directory; `cdgs-eval weights` lists every weight a run needs."
    )


def find_weight_file(filename: str, url: str, what: str, path: str | os.PathLike | None = None) -> Path:
    """The local path of a weight file, or a MissingWeightsError that says exactly what to do."""
    candidates = [Path(path)] if path is not None else [d / filename for d in _search_dirs()]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    looked = "\n  ".join(str(c) for c in candidates)
    raise MissingWeightsError(
        f"{what}: weight file {filename!r} not found. Looked in:\n  {looked}\n"
        f"Download it from {url} and put it in --weights-dir (${WEIGHTS_ENV}) or {_search_dirs()[-1]}, or pass its "
        f"path; `cdgs-eval weights` lists every weight a run needs."
    )


# --- RAFT (dynamic degree) ---------------------------------------------------------------------------------------

RAFT_FILE = "raft_large_C_T_V1-22a6c225.pth"
RAFT_URL = "https://download.pytorch.org/models/raft_large_C_T_V1-22a6c225.pth"


def load_raft(path: str | None = None) -> nn.Module:
    """torchvision's RAFT-large with its C_T_V1 weights (FlyingChairs + FlyingThings, the training of VBench's
    ``raft-things.pth``), from a local file; the maintained implementation, not a copy of RAFT."""
    from torchvision.models.optical_flow import raft_large

    weights = find_weight_file(RAFT_FILE, RAFT_URL, "RAFT-large (torchvision, C_T_V1)", path)
    model = raft_large(weights=None)
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    return mark_pretrained(model.eval())


# --- LPIPS-VGG -------------------------------------------------------------------------------------------------

VGG16_FILE, VGG16_URL = "vgg16-397923af.pth", "https://download.pytorch.org/models/vgg16-397923af.pth"
VGG19_FILE, VGG19_URL = "vgg19-dcbb9e9d.pth", "https://download.pytorch.org/models/vgg19-dcbb9e9d.pth"


def load_lpips_vgg(path: str | None = None) -> nn.Module:
    """LPIPS v0.1 with the VGG-16 backbone: the linear heads ship with ``lpips``, VGG-16 from a local file."""
    import lpips

    weights = find_weight_file(VGG16_FILE, VGG16_URL, "LPIPS-VGG backbone (torchvision VGG-16)", path)
    net = lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False)
    state = torch.load(weights, map_location="cpu", weights_only=True)
    features = {k.removeprefix("features."): v for k, v in state.items() if k.startswith("features.")}
    # lpips splits torchvision's vgg16().features into five slices that keep the original layer indices
    own = {}
    for name, _ in net.net.named_parameters():
        slice_name, index, kind = name.split(".")
        own[name] = features[f"{index}.{kind}"]
    net.net.load_state_dict(own)
    return mark_pretrained(net.eval())


# --- VGG-19 style features ---------------------------------------------------------------------------------------

STYLE_LAYERS = (0, 2, 5, 7, 10)  # conv1_1, conv1_2, conv2_1, conv2_2, conv3_1 of torchvision's vgg19().features


class StyleFeatures(nn.Module):
    """Pre-ReLU activations of chosen conv layers of a VGG-style ``features`` stack, on ImageNet-normalised input.

    Args:
        features: an ``nn.Sequential`` (e.g. ``torchvision.models.vgg19().features``).
        layers: indices in ``features`` whose outputs (before the following ReLU) are returned.

    Call with images `(N, 3, H, W)` in [-1, 1]; returns a list of `(N, C_l, H_l, W_l)` tensors.
    """

    mean = (0.485, 0.456, 0.406)
    std = (0.229, 0.224, 0.225)

    def __init__(self, features: nn.Sequential, layers=STYLE_LAYERS):
        super().__init__()
        self.layers = tuple(layers)
        self.features = features[: max(self.layers) + 1]

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        mean = torch.tensor(self.mean, device=images.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=images.device).view(1, 3, 1, 1)
        x = ((images + 1) / 2 - mean) / std
        out = []
        for index, layer in enumerate(self.features):
            x = layer(x)
            if index in self.layers:
                out.append(x.clone())  # the next ReLU is in place
        return out


def load_vgg19_style(path: str | None = None) -> StyleFeatures:
    from torchvision.models import vgg19

    weights = find_weight_file(VGG19_FILE, VGG19_URL, "Intra-Style-L backbone (torchvision VGG-19)", path)
    model = vgg19()
    model.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    return mark_pretrained(StyleFeatures(model.features).eval())


# --- CLIP -------------------------------------------------------------------------------------------------------


class ClipBackbone(nn.Module):
    """A CLIP model with its tokenizer and image normalisation (a module, so ``.to(device)`` moves the model).

    Args:
        model: has ``encode_image(pixels)`` and ``encode_text(tokens)`` (open_clip models do).
        tokenizer: ``tokenizer(list_of_str) -> tokens``.
        image_size: square input side.
        mean, std: per-channel normalisation of [0, 1] pixels.
    """

    def __init__(
        self,
        model: nn.Module,
        tokenizer,
        image_size: int = 224,
        mean: tuple = (0.48145466, 0.4578275, 0.40821073),
        std: tuple = (0.26862954, 0.26130258, 0.27577711),
    ):
        super().__init__()
        self.model, self.tokenizer, self.image_size, self.mean, self.std = model, tokenizer, image_size, mean, std

    def _device(self) -> torch.device:
        return next(self.model.parameters()).device

    def encode_image(self, images: torch.Tensor) -> torch.Tensor:
        """`(N, 3, H, W)` in [0, 1] -> `(N, D)` embeddings (resized to the input size, bicubic, as CLIP does)."""
        x = torch.nn.functional.interpolate(
            images.to(self._device()),
            size=(self.image_size, self.image_size),
            mode="bicubic",
            align_corners=False,
            antialias=True,
        ).clamp(0, 1)
        mean = torch.tensor(self.mean, device=x.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=x.device).view(1, 3, 1, 1)
        return self.model.encode_image((x - mean) / std)

    def encode_normalized(self, pixels: torch.Tensor) -> torch.Tensor:
        """`(N, 3, S, S)` pixels already resized and normalised (e.g. VBench's ``clip_transform``) -> `(N, D)`."""
        return self.model.encode_image(pixels.to(self._device()))

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        return self.model.encode_text(self.tokenizer(texts).to(self._device()))

    @property
    def _cdgs_pretrained(self) -> bool:
        return is_pretrained(self.model)


CLIP_SOURCES = {
    "ViT-B-32": "hf-hub:timm/vit_base_patch32_clip_224.openai (open_clip 'openai' ViT-B-32; VBench's background)",
    "ViT-L-14": "hf-hub:timm/vit_large_patch14_clip_224.openai (open_clip 'openai' ViT-L-14)",
}


def load_clip(name: str, path: str | None = None) -> ClipBackbone:
    """An OpenAI CLIP through open_clip (VBench's background consistency: ViT-B-32; aesthetic quality: ViT-L-14), from
    a local checkpoint file or the Hugging Face cache (offline)."""
    import open_clip

    if name not in CLIP_SOURCES:
        raise ValueError(f"`name` must be one of {sorted(CLIP_SOURCES)}, got {name!r}.")
    filename = f"open_clip_{name}_openai.bin"
    try:
        weights = find_weight_file(filename, CLIP_SOURCES[name], f"CLIP {name}", path)
        # OpenAI's weights were trained with QuickGELU; open_clip builds plain GELU for a file path unless told (the
        # 'openai' tag does it by itself). Every CLIP-based number moves without it (REFERENCES.md).
        model, _, _ = open_clip.create_model_and_transforms(name, pretrained=str(weights), force_quick_gelu=True)
    except MissingWeightsError:
        try:  # the Hugging Face cache, offline
            model, _, _ = open_clip.create_model_and_transforms(name, pretrained="openai")
        except Exception as error:
            raise MissingWeightsError(
                f"CLIP {name}: no local weights. Put the open_clip checkpoint for {CLIP_SOURCES[name]} at "
                f"--weights-dir/{filename} (${WEIGHTS_ENV}), or fill the Hugging Face cache once with `python -c "
                f"\"import open_clip; open_clip.create_model_and_transforms('{name}', pretrained='openai')\"` "
                f"({type(error).__name__}); `cdgs-eval weights` lists every weight a run needs."
            ) from error
    return ClipBackbone(mark_pretrained(model.eval()), open_clip.get_tokenizer(name))


# --- CLIP ViT-B/16 through transformers and torchmetrics (Mean-CLIP-S, frame CLIP score) ------------------------

HF_CLIP_ID = "openai/clip-vit-base-patch16"


class CLIPScoreModel(nn.Module):
    """A transformers ``CLIPModel`` and its ``CLIPProcessor``, scored by torchmetrics' ``clip_score`` as SyncDiffusion
    scores Mean-CLIP-S (``CLIPScore("openai/clip-vit-base-patch16")`` on 0..255 integer pixels).

    It stands in for the model in torchmetrics' call so that ``get_image_features`` / ``get_text_features`` return
    the projected embeddings: transformers 5 returns an output object there, which torchmetrics 1.9 does not unwrap
    (torchmetrics PR #3408)."""

    def __init__(self, model: nn.Module, processor):
        super().__init__()
        self.model, self.processor = model, processor

    @property
    def config(self):
        return self.model.config

    def get_image_features(self, pixel_values):
        out = self.model.get_image_features(pixel_values)
        return getattr(out, "pooler_output", out)

    def get_text_features(self, input_ids, attention_mask=None):
        out = self.model.get_text_features(input_ids, attention_mask)
        return getattr(out, "pooler_output", out)

    def score(self, images: torch.Tensor, texts: list[str]) -> torch.Tensor:
        """`(N, 3, H, W)` in [0, 1] and N prompts -> `(N,)` x100 cosines, each clamped at 0 (one image per call, as
        SyncDiffusion calls the metric)."""
        from torchmetrics.functional.multimodal import clip_score

        pixels = (images * 255).round().to(torch.int64)  # SyncDiffusion: ToTensor() * 255 -> int64
        device = next(self.model.parameters()).device
        return torch.stack(
            [
                clip_score(p.to(device), text, model_name_or_path=lambda: (self, self.processor)).float()
                for p, text in zip(pixels, texts, strict=True)
            ]
        )

    @property
    def _cdgs_pretrained(self) -> bool:
        return is_pretrained(self.model)


def load_hf_clip(model_id_or_path: str = HF_CLIP_ID) -> CLIPScoreModel:
    """transformers' CLIP ViT-B/16 (OpenAI weights) and its processor from a local directory or the Hugging Face cache
    (offline): the model torchmetrics' CLIPScore loads for SyncDiffusion's Mean-CLIP-S."""
    from transformers import CLIPModel, CLIPProcessor

    source = _hub_source(model_id_or_path)
    try:
        model = CLIPModel.from_pretrained(source, local_files_only=True)
        processor = CLIPProcessor.from_pretrained(source, local_files_only=True)
    except Exception as error:
        raise MissingWeightsError(_hub_missing("CLIP ViT-B/16", model_id_or_path, HF_CLIP_ID)) from error
    return CLIPScoreModel(mark_pretrained(model.eval()), processor)


def open_clip_bpe_tokenizer(folder: str | os.PathLike):
    """CLIP's BPE tokenizer as a transformers ``CLIPTokenizer``, written from the vocabulary open_clip ships (the same
    ``bpe_simple_vocab_16e6`` file OpenAI's CLIP uses), so it is available offline."""
    import json

    import open_clip
    from transformers import CLIPTokenizer

    bpe = open_clip.tokenizer.SimpleTokenizer()
    names = {"<start_of_text>": "<|startoftext|>", "<end_of_text>": "<|endoftext|>"}  # open_clip's / OpenAI's names
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "vocab.json").write_text(json.dumps({names.get(k, k): v for k, v in bpe.encoder.items()}))
    merges = sorted(bpe.bpe_ranks, key=bpe.bpe_ranks.get)
    (folder / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"))


def random_hf_clip() -> CLIPScoreModel:
    """CLIP ViT-B/16's architecture with random weights and CLIP's real tokenizer (dry runs only)."""
    import tempfile

    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    config = CLIPConfig(
        text_config={"hidden_size": 512, "intermediate_size": 2048, "num_attention_heads": 8, "num_hidden_layers": 12},
        vision_config={
            "hidden_size": 768,
            "intermediate_size": 3072,
            "num_attention_heads": 12,
            "num_hidden_layers": 12,
            "patch_size": 16,
            "image_size": 224,
        },
        projection_dim=512,
    )
    with tempfile.TemporaryDirectory() as folder:
        tokenizer = open_clip_bpe_tokenizer(folder)
    return CLIPScoreModel(
        CLIPModel(config).eval(), CLIPProcessor(image_processor=CLIPImageProcessor(), tokenizer=tokenizer)
    )


# --- DINO (subject consistency) and the LAION aesthetic head -----------------------------------------------------

DINO_HUB_ID = "facebook/dino-vitb16"


def load_dino(model_id_or_path: str = DINO_HUB_ID) -> nn.Module:
    """DINO ViT-B/16 from a local directory or the Hugging Face cache: CLS features after the final LayerNorm."""
    from transformers import ViTModel

    try:
        model = ViTModel.from_pretrained(_hub_source(model_id_or_path), local_files_only=True, add_pooling_layer=False)
    except Exception as error:
        raise MissingWeightsError(_hub_missing("DINO ViT-B/16", model_id_or_path, DINO_HUB_ID)) from error
    return mark_pretrained(ViTCLSFeatures(model).eval())


class ViTCLSFeatures(nn.Module):
    """Wraps a transformers ``ViTModel``: `(N, 3, H, W)` normalised pixels -> `(N, D)` CLS token (post-LayerNorm)."""

    def __init__(self, vit):
        super().__init__()
        self.vit = vit

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.vit(pixel_values=pixels, interpolate_pos_encoding=True).last_hidden_state[:, 0]


AESTHETIC_FILE = "sa_0_4_vit_l_14_linear.pth"
AESTHETIC_URL = "https://github.com/LAION-AI/aesthetic-predictor/raw/main/sa_0_4_vit_l_14_linear.pth"


def load_aesthetic_head(path: str | None = None) -> nn.Module:
    """LAION aesthetic predictor V1: a Linear(768, 1) on L2-normalised CLIP ViT-L/14 image features."""
    weights = find_weight_file(AESTHETIC_FILE, AESTHETIC_URL, "LAION aesthetic predictor V1", path)
    head = nn.Linear(768, 1)
    head.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
    return mark_pretrained(head.eval())


# --- MUSIQ (imaging quality) -----------------------------------------------------------------------------------

MUSIQ_FILE = "musiq_spaq_ckpt-358bb6af.pth"
MUSIQ_URL = "https://github.com/chaofengc/IQA-PyTorch/releases/download/v0.1-weights/musiq_spaq_ckpt-358bb6af.pth"


def _pyiqa_musiq():
    try:
        from pyiqa.archs.musiq_arch import MUSIQ
    except ImportError as error:
        raise ImportError(
            "imaging quality needs pyiqa (the MUSIQ implementation VBench itself imports): "
            "pip install 'cdgs-gen[vbench]' (or pip install pyiqa)."
        ) from error
    return MUSIQ


def load_musiq(path: str | None = None) -> nn.Module:
    """pyiqa's MUSIQ with the SPAQ weights VBench uses, built as VBench builds it
    (``MUSIQ(pretrained_model_path=...)``, pyiqa's own loader), from a local file."""
    weights = find_weight_file(MUSIQ_FILE, MUSIQ_URL, "MUSIQ (pyiqa, SPAQ)", path)
    model = _pyiqa_musiq()(pretrained_model_path=str(weights))
    return mark_pretrained(model.eval())


def random_musiq() -> nn.Module:
    """The same MUSIQ architecture with random weights (dry runs and tests only)."""
    return _pyiqa_musiq()(pretrained=False).eval()


# --- ViCLIP (overall consistency) ------------------------------------------------------------------------------

VICLIP_FILE = "ViClip-InternVid-10M-FLT.pth"
VICLIP_URL = "https://huggingface.co/OpenGVLab/VBench_Used_Models/resolve/main/ViClip-InternVid-10M-FLT.pth"


def load_viclip(path: str | None = None) -> nn.Module:
    """ViCLIP-L/14 (InternVid-10M-FLT), VBench's overall-consistency model: the official file's ``model`` state dict,
    loaded strictly into :class:`cdgs_gen.eval.viclip.ViCLIP`."""
    from .viclip import ViCLIP

    weights = find_weight_file(VICLIP_FILE, VICLIP_URL, "ViCLIP-L/14 (InternVid-10M-FLT)", path)
    try:
        checkpoint = torch.load(weights, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # a training checkpoint may pickle its config beside the tensors, which torch's safe loader refuses; VBench
        # loads this published file with plain torch.load, and so does this fallback (only for that file)
        checkpoint = torch.load(weights, map_location="cpu", weights_only=False)
    state = checkpoint["model"] if isinstance(checkpoint, dict) and "model" in checkpoint else checkpoint
    model = ViCLIP()
    model.load_state_dict(state)
    return mark_pretrained(model.eval())
