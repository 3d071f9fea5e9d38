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
    FlowMatchEulerDiscreteScheduler,
    UniPCMultistepScheduler,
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


def unipc_flow(**config):
    """Wan's scheduler: UniPC on flow sigmas with a flow-velocity model (its shipped shift for 480p)."""
    config = {"prediction_type": "flow_prediction", "use_flow_sigmas": True, "flow_shift": 3.0, **config}
    return UniPCMultistepScheduler(**config)


def flow_euler(**config):
    """FLUX / SD3's scheduler with SD3's static shift."""
    return FlowMatchEulerDiscreteScheduler(**{"shift": 3.0, **config})


unipc_flow.__name__ = "UniPCMultistepScheduler(flow)"
flow_euler.__name__ = "FlowMatchEulerDiscreteScheduler(shift=3)"

FLOW_SCHEDULERS = [flow_euler, FlowMatchEulerDiscreteScheduler, unipc_flow]

ALL_SUPPORTED = [
    DDIMScheduler,
    DDPMScheduler,
    EulerDiscreteScheduler,
    EulerAncestralDiscreteScheduler,
    DPMSolverMultistepScheduler,
    CogVideoXDDIMScheduler,
    CogVideoXDPMScheduler,
    UniPCMultistepScheduler,
    *FLOW_SCHEDULERS,
]


def model_levels(scheduler):
    """``(alphas_cumprod, prediction_type)`` for a closed-form model of ``scheduler``'s family: a flow-matching model
    has no alphas_cumprod table (its timestep is its flow level x 1000) and predicts the velocity."""
    if isinstance(scheduler, FlowMatchEulerDiscreteScheduler):
        return None, "flow_prediction"
    if scheduler.config.prediction_type == "flow_prediction":
        return None, "flow_prediction"
    return scheduler.alphas_cumprod, scheduler.config.prediction_type


def gaussian_denoiser(scheduler, dim, mean=0.5, std=0.3, prediction_type=None):
    """One Gaussian over `dim`-value windows: the exact model of N(mean, std^2) data."""
    means = torch.full((1, dim), mean)
    table, kind = model_levels(scheduler)
    return GaussianMixtureDenoiser(means, std, None, table, prediction_type=prediction_type or kind)


def free_port() -> int:
    """A TCP port free on this machine now (for a process group or a page under test; never the default 29500,
    which another job on the machine may hold)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def accelerate_cli(*cli_args: str, processes: int = 2) -> list[str]:
    """``accelerate launch`` of ``cdgs_gen.apps.cli`` on ``processes`` CPU processes of this machine (a free port)."""
    import sys

    launch = [
        "--num_processes",
        str(processes),
        "--cpu",
        "--num_machines",
        "1",
        "--main_process_port",
        str(free_port()),
    ]
    launch += ["--mixed_precision", "no", "--dynamo_backend", "no"]
    return [sys.executable, "-m", "accelerate.commands.launch", *launch, "-m", "cdgs_gen.apps.cli", *cli_args]
