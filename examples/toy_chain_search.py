"""The guided search on the paper's toy chain, with the exact-score model: prints one plan per method."""

import torch
from diffusers import DDIMScheduler

from cdgs_gen import CDGSConfig, ResamplingScheduler, guided_search
from cdgs_gen.toy import ToyChain

for method, candidates in (("multidiffusion", 1), ("resample", 1), ("cdgs", 10)):
    scheduler = DDIMScheduler(beta_schedule="squaredcos_cap_v2", clip_sample=False)
    scheduler.set_timesteps(50)
    chain = ToyChain(horizon=10)
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(candidates, 10, generator=generator, dtype=torch.float64)
    result = guided_search(
        chain.denoiser(scheduler.alphas_cumprod),
        noise,
        ResamplingScheduler(scheduler, eta=1.0),
        chain.compositor(),
        CDGSConfig(method=method, num_candidates=candidates),
        generator=generator,
        anchors=chain.anchors(),
    )
    plan = result.latents[0]
    print(f"{method:<15} coherent={bool(chain.success(plan[None]))}  " + " ".join(f"{v:+.2f}" for v in plan))
