"""The torchmetrics base every metric class here shares: a weighted mean kept as two summed states.

``update`` adds a batch's per-sample values (and weights: 1 per sample, or a video's F - 1 frame pairs for VBench's
consistency dimensions) to ``total`` and ``weight``; ``compute`` is ``total / weight``. Both states reduce by sum
across processes, so ``compute`` under torch.distributed (``accelerate launch``) is the mean over every process's
samples; they are float64 so that the reduction order does not move the number. ``forward`` gives the batch's value
(torchmetrics' ``full_state_update = False`` path), and ``last_values`` holds the last batch's per-sample values.

Backbones are submodules (``metric.to(device)`` moves them) and are never put in training mode: LPIPS's heads carry
dropout, which would make the value random.
"""

from __future__ import annotations

import torch
from torchmetrics import Metric

from .backbones import resolve_backbone


class WeightedMeanMetric(Metric):
    is_differentiable = False
    full_state_update = False
    higher_is_better: bool | None = None
    #: the backbone attributes (for ``train()``, which keeps them in eval mode)
    backbone_names: tuple[str, ...] = ()

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("total", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("weight", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.last_values = torch.empty(0)

    def _backbone(self, name: str, backbone, default_loader, allow_random_weights: bool, what: str):
        """Resolves (module, factory or None for the default loader), checks for real weights, and registers it."""
        module = resolve_backbone(backbone, default_loader, allow_random_weights, what)
        if isinstance(module, torch.nn.Module):
            module.eval().requires_grad_(False)
        setattr(self, name, module)
        return module

    def _accumulate(self, values: torch.Tensor, weights: torch.Tensor | None = None) -> None:
        values = values.detach().reshape(-1).to(self.total.device, torch.float64)
        weights = torch.ones_like(values) if weights is None else weights.to(values)
        self.total += (values * weights).sum()
        self.weight += weights.sum()
        self.last_values = values.float().cpu()

    def compute(self) -> torch.Tensor:
        # before any update torchmetrics' wrapper has already warned ("compute ... called before the update"); the
        # value is then NaN (0 / 0), as torchmetrics' own means (MeanMetric, CLIPScore) give
        return (self.total / self.weight).float()

    def train(self, mode: bool = True):
        super().train(mode)
        for name in self.backbone_names:
            module = getattr(self, name, None)
            if isinstance(module, torch.nn.Module):
                module.eval()
        return self


__all__ = ["WeightedMeanMetric"]
