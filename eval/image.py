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
    without shuffling: process q's k-th panorama comes after process q - 1's k-th and before q + 1's), so
    ``compute()`` gives the one-process value. As torchmetrics does with its states, nothing is exchanged in
    ``update``: it keeps this process's panoramas (on the CPU) and ``compute()`` (or torchmetrics' ``sync()``) gathers
    every process's sizes once, draws the views in that order and scores its own. So processes may update a
    different number of times, with batches of any size. ``sync_crops=False`` leaves the stream to the caller, who
    calls :meth:`skip` with the size of each panorama scored elsewhere (``cdgs-eval``, which knows every file, does;
    it then keeps no panorama).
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
        self._pending: list[tuple[torch.Tensor, str]] = []  # (panorama, prompt) waiting for compute()'s views

    def update(self, images: torch.Tensor, texts: list[str]) -> None:
        if self.views == "random" and self._in_a_group():  # the views are drawn at compute()
            images = check_images(images, (0.0, 1.0))
            if len(texts) != len(images):
                raise ValueError(f"`texts` must have one prompt per panorama ({len(images)}), got {len(texts)}.")
            self._pending.extend((image.detach().cpu(), text) for image, text in zip(images, texts))
            return
        scores = panorama_clip_score(images, texts, self.clip, self.crop, self.views, generator=self.generator)
        self._accumulate(scores)

    def _in_a_group(self) -> bool:
        import torch.distributed as dist

        return self.sync_crops and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1

    def _score_pending(self) -> None:
        """Draws every process's views in the one-process order (one all-gather of the panoramas' sizes, made by
        every process once per compute) and scores this process's own."""
        import torch.distributed as dist

        if not self._in_a_group():
            return
        mine = [(int(image.shape[-2]), int(image.shape[-1])) for image, _ in self._pending]
        sizes: list = [None] * dist.get_world_size()
        dist.all_gather_object(sizes, mine)
        positions, rank = [], dist.get_rank()
        for k in range(max(len(shard) for shard in sizes)):
            for q, shard in enumerate(sizes):
                if k < len(shard):
                    drawn = draw_crop(self.generator, *shard[k], self.crop)
                    if q == rank:
                        positions.append(drawn)
        pending, self._pending = self._pending, []
        device = self.total.device
        for (image, text), position in zip(pending, positions, strict=True):
            score = panorama_clip_score(image[None].to(device), [text], self.clip, self.crop, positions=[position])
            self._accumulate(score)

    def sync(self, *args, **kwargs):
        # every compute() enters here, synced or not: the kept panoramas are scored before the states are reduced
        self._score_pending()
        return super().sync(*args, **kwargs)

    def forward(self, *args, **kwargs):
        # torchmetrics' forward resets before it scores the batch: the panoramas kept so far are scored first
        self._score_pending()
        return super().forward(*args, **kwargs)

    def reset(self) -> None:
        super().reset()
        self._pending = []

    def skip(self, height: int, width: int) -> None:
        """Advances the crop stream past a panorama of this size without scoring it (``sync_crops=False``: with
        ``sync_crops=True`` in a process group the other processes' panoramas are drawn for at ``compute()``)."""
        if self.views == "random" and self._in_a_group():
            raise ValueError(
                "skip() with `sync_crops=True` in a process group would draw those views twice: the metric draws "
                "every process's views at compute(); pass sync_crops=False to keep the stream yourself."
            )
        if self.views == "random":
            draw_crop(self.generator, height, width, self.crop)


__all__ = ["IntraLPIPS", "IntraStyleLoss", "PanoramaCLIPScore", "check_images"]
