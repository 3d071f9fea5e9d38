"""Shared builders for the core tests (closed-form models, schedulers)."""

import torch
from diffusers import (
    CogVideoXDDIMScheduler,
    CogVideoXDPMScheduler,
    DDIMScheduler,
    DDPMScheduler,
    DPMSolverMultistepScheduler,
    EulerAncestralDiscreteScheduler,
    EulerDiscreteScheduler,
)

from cdgs_gen.toy import GaussianMixtureDenoiser


def make_scheduler(cls, steps=20, **config):
    if cls is DDIMScheduler:
        config.setdefault("clip_sample", False)
    if cls in (CogVideoXDDIMScheduler, CogVideoXDPMScheduler):
        config.setdefault("prediction_type", "v_prediction")
    scheduler = cls(**config)
    scheduler.set_timesteps(steps)
    return scheduler


ALL_SUPPORTED = [
    DDIMScheduler,
    DDPMScheduler,
    EulerDiscreteScheduler,
    EulerAncestralDiscreteScheduler,
    DPMSolverMultistepScheduler,
    CogVideoXDDIMScheduler,
    CogVideoXDPMScheduler,
]


def gaussian_denoiser(scheduler, dim, mean=0.5, std=0.3, prediction_type=None):
    """One Gaussian over `dim`-value windows: the exact model of N(mean, std^2) data."""
    means = torch.full((1, dim), mean)
    return GaussianMixtureDenoiser(
        means,
        std,
        None,
        scheduler.alphas_cumprod,
        prediction_type=prediction_type or scheduler.config.prediction_type,
    )


def free_port() -> int:
    """A TCP port free on this machine now (for a process group or a page under test; never the default 29500,
    which another job on the machine may hold)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
