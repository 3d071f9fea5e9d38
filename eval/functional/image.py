"""Panorama metrics of the SyncDiffusion protocol (the paper's panorama table), functional forms: Intra-LPIPS,
Intra-Style-L and Mean-CLIP-S. Their torchmetrics classes (same names in CamelCase) are in :mod:`cdgs_gen.eval.image`.

Images are `(N, 3, H, W)` float tensors in [-1, 1] (Intra-LPIPS, Intra-Style-L) or [0, 1] / uint8 (CLIP score),
as each function says; shapes and ranges are checked and a wrong one is named in the error.
"""

from __future__ import annotations

import itertools

import numpy as np
import torch

STYLE_AGGREGATIONS = ("sum", "mean")


def check_images(images: torch.Tensor, value_range: tuple[float, float], name: str = "images") -> torch.Tensor:
    """Validates `(N, 3, H, W)` float images in ``value_range`` (uint8 is converted when the range is [0, 1])."""
    if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ValueError(f"`{name}` must be a (N, 3, H, W) tensor, got {shape}.")
    if images.dtype == torch.uint8:
        if value_range != (0.0, 1.0):
            raise ValueError(f"`{name}` must be float in {list(value_range)}, got uint8.")
        images = images.float() / 255
    low, high = float(images.min()), float(images.max())
    if low < value_range[0] - 1e-3 or high > value_range[1] + 1e-3:
        raise ValueError(f"`{name}` must lie in {list(value_range)}, got values in [{low:.3f}, {high:.3f}].")
    return images.float()


def crop_starts(size: int, crop: int, stride: int) -> list[int]:
    """Starts of crops of ``crop`` px every ``stride`` px that fit inside ``size`` (no padding, no partial crop)."""
    if crop < 1 or stride < 1:
        raise ValueError(f"`crop` and `stride` must be positive, got crop={crop}, stride={stride}.")
    if crop > size:
        raise ValueError(f"`crop` {crop} px is larger than the image side {size} px.")
    return list(range(0, size - crop + 1, stride))


def view_crops(image: torch.Tensor, crop: int = 512, stride: int = 512) -> torch.Tensor:
    """`(3, H, W)` -> `(V, 3, crop, crop)` views on a grid (SyncDiffusion: 512 px views at stride 512)."""
    hs, ws = crop_starts(image.shape[-2], crop, stride), crop_starts(image.shape[-1], crop, stride)
    return torch.stack([image[:, h : h + crop, w : w + crop] for h in hs for w in ws])


def intra_lpips(
    images: torch.Tensor, net, crop: int = 512, stride: int = 512, pair_batch: int | None = 4
) -> torch.Tensor:
    """Mean LPIPS over all pairs of non-overlapping views of each panorama. `(N, 3, H, W)` in [-1, 1] -> `(N,)`.

    ``pair_batch`` pairs go through the network at a time (None: every pair at once, the old behaviour, about 10 GB
    at 512x3072 on CPU); the mean is the same up to float rounding."""
    if pair_batch is not None and (not isinstance(pair_batch, int) or pair_batch < 1):
        raise ValueError(f"`pair_batch` must be None or a positive int, got {pair_batch!r}.")
    images = check_images(images, (-1.0, 1.0))
    scores = []
    for image in images:
        views = view_crops(image, crop, stride)
        pairs = list(itertools.combinations(range(len(views)), 2))
        if not pairs:
            raise ValueError(
                f"a panorama of {tuple(image.shape[-2:])} px has one {crop}-px view: no pairs to compare."
            )
        i, j = (torch.tensor(p) for p in zip(*pairs))
        step = len(pairs) if pair_batch is None else pair_batch
        with torch.no_grad():
            d = torch.cat(
                [net(views[i[s : s + step]], views[j[s : s + step]]).flatten() for s in range(0, len(i), step)]
            )
        scores.append(d.double().mean().to(d.dtype))
    return torch.stack(scores)


def gram_matrix(features: torch.Tensor) -> torch.Tensor:
    """`(N, C, H, W)` -> `(N, C, C)` Gram matrix F F^T / (C * H * W) (Gatys et al.; SyncDiffusion's normalisation)."""
    n, c, h, w = features.shape
    f = features.reshape(n, c, h * w)
    return f @ f.transpose(1, 2) / (c * h * w)


def style_loss(features_a: list[torch.Tensor], features_b: list[torch.Tensor]) -> torch.Tensor:
    """Sum over layers of the MSE between Gram matrices. Lists of `(N, C_l, H_l, W_l)` -> `(N,)`."""
    total = 0
    for fa, fb in zip(features_a, features_b, strict=True):
        total = total + ((gram_matrix(fa) - gram_matrix(fb)) ** 2).mean(dim=(1, 2))
    return total


def intra_style_loss(
    images: torch.Tensor, features, crop: int = 512, stride: int = 512, aggregation: str = "sum"
) -> torch.Tensor:
    """Style loss between all pairs of views of each panorama. `(N, 3, H, W)` in [-1, 1] -> `(N,)`.

    ``aggregation="sum"`` is what SyncDiffusion's published code (and so the paper's table) reports: the SUM over
    pairs, which grows with the number of pairs; ``"mean"`` is the average over pairs, comparable across widths.
    As SyncDiffusion's ``T.Resize(512)`` before cropping, a panorama whose shorter side is not the view size is first
    resized so that it is (bilinear, antialiased as PIL's resize is); a 512-px-high panorama is left as it is.
    """
    if aggregation not in STYLE_AGGREGATIONS:
        raise ValueError(f"`aggregation` must be one of {STYLE_AGGREGATIONS}, got {aggregation!r}.")
    images = check_images(images, (-1.0, 1.0))
    scores = []
    for image in images:
        if min(image.shape[-2:]) != crop:
            from torchvision.transforms import InterpolationMode
            from torchvision.transforms import functional as TF

            image = TF.resize(image, crop, interpolation=InterpolationMode.BILINEAR, antialias=True)
        views = view_crops(image, crop, stride)
        pairs = list(itertools.combinations(range(len(views)), 2))
        if not pairs:
            raise ValueError(
                f"a panorama of {tuple(image.shape[-2:])} px has one {crop}-px view: no pairs to compare."
            )
        with torch.no_grad():
            feats = features(views)
        i, j = (torch.tensor(p) for p in zip(*pairs))
        losses = style_loss([f[i] for f in feats], [f[j] for f in feats])
        scores.append(losses.sum() if aggregation == "sum" else losses.mean())
    return torch.stack(scores)


def clip_score(images: torch.Tensor, texts: list[str], clip) -> torch.Tensor:
    """100 * max(cos(image, text), 0) per pair. Images `(N, 3, H, W)` in [0, 1] or uint8 -> `(N,)`.

    A ``clip`` with a ``score`` method (:class:`cdgs_gen.eval.backbones.CLIPScoreModel`: transformers' CLIP through
    torchmetrics' ``clip_score``, SyncDiffusion's protocol) scores the pairs itself; otherwise the cosine of its
    ``encode_image`` / ``encode_text`` embeddings is used (open_clip backbones, test stand-ins)."""
    images = check_images(images, (0.0, 1.0))
    if len(texts) != images.shape[0]:
        raise ValueError(f"`texts` must have one prompt per image ({images.shape[0]}), got {len(texts)}.")
    with torch.no_grad():
        if hasattr(clip, "score"):
            return clip.score(images, list(texts))
        img = torch.nn.functional.normalize(clip.encode_image(images).float(), dim=-1)
        txt = torch.nn.functional.normalize(clip.encode_text(list(texts)).float(), dim=-1)
    return (100 * (img * txt).sum(-1)).clamp(min=0)


def crop_stream(seed: int = 2023) -> np.random.RandomState:
    """The random-view stream of SyncDiffusion's ``crop_panorama.py``: NumPy's legacy generator seeded once."""
    return np.random.RandomState(seed)


def draw_crop(generator: np.random.RandomState, height: int, width: int, crop: int) -> tuple[int, int]:
    """The (top, left) of the next random ``crop`` x ``crop`` view, as SyncDiffusion draws it: ``left =
    randint(0, W - crop)`` (so W must exceed ``crop``) over the full height; a panorama taller than ``crop`` (not in
    SyncDiffusion, which asserts H = 512) also draws ``top = randint(0, H - crop)``. The same draws happen whether or
    not the view is then scored, so a process that skips a panorama evaluated elsewhere stays on the stream."""
    if height < crop or width <= crop:
        raise ValueError(
            f"`crop` {crop} px needs a panorama at least that high and wider than it, got {height}x{width} px."
        )
    left = int(generator.randint(0, width - crop))
    top = int(generator.randint(0, height - crop)) if height > crop else 0
    return top, left


def panorama_clip_score(
    images: torch.Tensor,
    texts: list[str],
    clip,
    crop: int = 512,
    views: str = "random",
    seed: int = 2023,
    generator: np.random.RandomState | None = None,
    positions: list[tuple[int, int]] | None = None,
) -> torch.Tensor:
    """Mean-CLIP-S per panorama: CLIP score of one random `crop` x `crop` view drawn from ``generator`` (default: a new
    :func:`crop_stream` of ``seed``, SyncDiffusion's 2023), or at the given ``positions`` (top, left) per panorama
    (already drawn), or the mean over all non-overlapping views (``views="all"``). Images in [0, 1] or uint8 ->
    `(N,)`."""
    images = check_images(images, (0.0, 1.0))
    if views not in ("random", "all"):
        raise ValueError(f"`views` must be 'random' or 'all', got {views!r}.")
    generator = generator if generator is not None else crop_stream(seed)
    scores = []
    for image, text in zip(images, texts, strict=True):
        if views == "random":
            top, left = (
                positions[len(scores)] if positions is not None else draw_crop(generator, *image.shape[-2:], crop)
            )
            crops = image[None, :, top : top + crop, left : left + crop]
        else:
            crops = view_crops(image, crop, crop)
        scores.append(clip_score(crops, [text] * len(crops), clip).mean())
    return torch.stack(scores)
