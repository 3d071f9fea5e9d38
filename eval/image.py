"""torchmetrics classes of the SyncDiffusion panorama protocol, over :mod:`cdgs_gen.eval.functional.image`.

Each ``update(images, ...)`` adds one value per panorama; ``compute()`` is their mean over every update (and every
process, under torch.distributed); ``forward`` returns the batch's mean. Images are `(N, 3, H, W)`: in [-1, 1] for
Intra-LPIPS and Intra-Style-L, in [0, 1] or uint8 for the CLIP score.
"""

from __future__ import annotations

import numpy as np
import torch

from .backbones import load_hf_clip, load_lpips_vgg, load_vgg19_style
from .functional.image import (
    STYLE_AGGREGATIONS,
    check_images,
    crop_stream,
    draw_crop,
    intra_lpips,
    intra_style_loss,
    panorama_clip_score,
)
from .metric_base import WeightedMeanMetric


class IntraLPIPS(WeightedMeanMetric):
    """Intra-LPIPS (lower = more coherent views). ``net``: an LPIPS module or factory (default LPIPS-VGG)."""

    higher_is_better = False
    backbone_names = ("net",)

    def __init__(
        self,
        net=None,
        crop: int = 512,
        stride: int = 512,
        pair_batch: int | None = 4,
        allow_random_weights: bool = False,
        **kwargs,
    ):
        super().__init__(**kwargs)
        self._backbone("net", net, load_lpips_vgg, allow_random_weights, "LPIPS")
        self.crop, self.stride, self.pair_batch = crop, stride, pair_batch

    def update(self, images: torch.Tensor) -> None:
        self._accumulate(intra_lpips(images, self.net, self.crop, self.stride, self.pair_batch))


class IntraStyleLoss(WeightedMeanMetric):
    """Intra-Style-L (lower = more uniform style). ``aggregation`` ``"sum"`` (published) or ``"mean"`` over pairs."""

    higher_is_better = False
    backbone_names = ("features",)

    def __init__(
        self,
        features=None,
        crop: int = 512,
        stride: int = 512,
        aggregation: str = "sum",
        allow_random_weights: bool = False,
        **kwargs,
    ):
        if aggregation not in STYLE_AGGREGATIONS:
            raise ValueError(f"`aggregation` must be one of {STYLE_AGGREGATIONS}, got {aggregation!r}.")
        super().__init__(**kwargs)
        self._backbone("features", features, load_vgg19_style, allow_random_weights, "VGG-19 style")
        self.crop, self.stride, self.aggregation = crop, stride, aggregation

    def update(self, images: torch.Tensor) -> None:
        self._accumulate(intra_style_loss(images, self.features, self.crop, self.stride, self.aggregation))


class PanoramaCLIPScore(WeightedMeanMetric):
    """Mean-CLIP-S (higher = better prompt alignment): the x100 CLIP ViT-B/16 score (transformers' model through
    torchmetrics, as SyncDiffusion) of one random view per panorama (SyncDiffusion's NumPy stream seeded 2023, over
    the panoramas in order), or of all views.

    ``generator`` (optional) is the crop stream to draw from. ``reset()`` keeps the stream where it is (torchmetrics'
    ``forward`` resets internally); reseed with ``metric.generator.seed(seed)``.

    In a torch.distributed process group (``sync_crops=True``, the default) the random views are those of one process
    going through every process's panoramas in the order a round-robin split deals them (``DistributedSampler``
    without shuffling: process q's j-th panorama of each ``update`` comes after process q - 1's and before q + 1's):
    every ``update`` gathers the sizes of the other processes' batches (one small all-gather) and draws their views
    too, so ``compute()`` gives the one-process value. Every process must call ``update`` the same number of times
    (``DistributedSampler`` pads for that). ``sync_crops=False`` leaves the stream to the caller, who calls
    :meth:`skip` with the size of each panorama scored elsewhere (``cdgs-eval``, which knows every file, does).
    """

    higher_is_better = True
    backbone_names = ("clip",)

    def __init__(
        self,
        clip=None,
        crop: int = 512,
        views: str = "random",
        seed: int = 2023,
        generator: np.random.RandomState | None = None,
        allow_random_weights: bool = False,
        sync_crops: bool = True,
        **kwargs,
    ):
        if views not in ("random", "all"):
            raise ValueError(f"`views` must be 'random' or 'all', got {views!r}.")
        super().__init__(**kwargs)
        self._backbone("clip", clip, load_hf_clip, allow_random_weights, "CLIP ViT-B/16")
        self.crop, self.views, self.seed = crop, views, seed
        self.generator = generator if generator is not None else crop_stream(seed)
        self.sync_crops = bool(sync_crops)

    def update(self, images: torch.Tensor, texts: list[str]) -> None:
        positions = self._positions_in_the_group(images) if self.views == "random" else None
        self._accumulate(
            panorama_clip_score(
                images, texts, self.clip, self.crop, self.views, generator=self.generator, positions=positions
            )
        )

    def _positions_in_the_group(self, images: torch.Tensor) -> list[tuple[int, int]] | None:
        """This process's views, drawn as one process would draw every process's batch (see the class doc); None
        outside a process group (the batch draws its own)."""
        import torch.distributed as dist

        if not (self.sync_crops and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return None
        size = (int(images.shape[0]), int(images.shape[-2]), int(images.shape[-1]))
        sizes: list = [None] * dist.get_world_size()
        dist.all_gather_object(sizes, size)
        mine, rank = [], dist.get_rank()
        for j in range(max(n for n, _, _ in sizes)):
            for q, (n, h, w) in enumerate(sizes):
                if j < n:
                    drawn = draw_crop(self.generator, h, w, self.crop)
                    if q == rank:
                        mine.append(drawn)
        return mine

    def skip(self, height: int, width: int) -> None:
        """Advances the crop stream past a panorama of this size without scoring it."""
        if self.views == "random":
            draw_crop(self.generator, height, width, self.crop)


__all__ = ["IntraLPIPS", "IntraStyleLoss", "PanoramaCLIPScore", "check_images"]
