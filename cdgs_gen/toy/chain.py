"""The paper's running example: a chain x_1..x_H with two coherent modes (all positive or all negative).

Pair windows (x_i, x_{i+1}) with stride 1. The start and the goal are ~N(0, 0.2); every middle variable is
+-0.75 (std 0.1), and a pair factor only allows neighbours of the *same* sign, so a valid plan keeps one sign all the
way. The first factor is (start, middle), the middle factors (middle, middle), the last (middle, goal). Naive
composition can start positive and end negative; the windows across the switch then average modes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..compositor import WindowCompositor
from ..search import Anchors
from ..windows import plan_windows
from .mixture import GaussianMixtureDenoiser


@dataclass
class ToyChain:
    """Chain domain of horizon ``horizon`` (>= 3 variables).

    Attributes:
        horizon: number of variables H; there are H - 1 pair windows.
        mode: the middle modes are +-mode.
        mode_std: std of a middle variable around its mode.
        end_std: std of start and goal around 0.
        anchor_value: the clean value start and goal are held at.
    """

    horizon: int
    mode: float = 0.75
    mode_std: float = 0.1
    end_std: float = 0.2
    anchor_value: float = 0.0

    def __post_init__(self):
        if not isinstance(self.horizon, int) or self.horizon < 3:
            raise ValueError(f"`horizon` must be an int >= 3, got {self.horizon!r}.")

    def denoiser(
        self, alphas_cumprod: torch.Tensor | None, prediction_type: str = "epsilon"
    ) -> GaussianMixtureDenoiser:
        m, s, e = self.mode, self.mode_std, self.end_std
        means = torch.tensor(
            [
                [[0.0, m], [0.0, -m]],  # first factor (start, x_2)
                [[m, m], [-m, -m]],  # middle factors: same sign only
                [[m, 0.0], [-m, 0.0]],  # last factor (x_{H-1}, goal)
            ]
        )
        stds = torch.tensor([[[e, s], [e, s]], [[s, s], [s, s]], [[s, e], [s, e]]])
        num_windows = self.horizon - 1
        factor = torch.ones(num_windows, dtype=torch.long)
        factor[0], factor[-1] = 0, 2
        if num_windows == 2:  # H = 3: the only windows are the first and the last factor
            factor = torch.tensor([0, 2])
        return GaussianMixtureDenoiser(
            means, stds, None, alphas_cumprod, window_factor=factor, prediction_type=prediction_type
        )

    def compositor(self, max_batch: int | None = None) -> WindowCompositor:
        return WindowCompositor({1: plan_windows(self.horizon, 2, 1)}, max_batch=max_batch)

    def anchors(self) -> Anchors:
        mask = torch.zeros(1, self.horizon, dtype=torch.bool)
        mask[0, 0] = mask[0, -1] = True
        return Anchors(mask=mask, values=torch.full((1, self.horizon), self.anchor_value, dtype=torch.float64))

    def success(self, plans: torch.Tensor, tol: float = 0.3, end_tol: float = 0.6) -> torch.Tensor:
        """`(N, H)` plans -> `(N,)` bool: every middle value within ``tol`` of +-mode with one sign throughout,
        and both ends within ``end_tol`` of 0 (every window in distribution)."""
        mid = plans[:, 1:-1]
        pos = ((mid - self.mode).abs() < tol).all(dim=1)
        neg = ((mid + self.mode).abs() < tol).all(dim=1)
        ends = (plans[:, [0, -1]].abs() < end_tol).all(dim=1)
        return (pos | neg) & ends
