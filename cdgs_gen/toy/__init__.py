"""Closed-form (exact-score) denoisers and synthetic domains for tests, benchmarks and demos."""

from .chain import ToyChain
from .mixture import GaussianMixtureDenoiser, abar_at_timestep

__all__ = ["GaussianMixtureDenoiser", "ToyChain", "abar_at_timestep"]
