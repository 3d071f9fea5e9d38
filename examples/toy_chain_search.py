"""The guided search on the paper's toy chain, with the exact-score model: prints one plan per method."""

import torch
from diffusers import DDIMScheduler

from cdgs_gen import CDGSConfig, ResamplingScheduler, guided_search
from cdgs_gen.toy import ToyChain

CONFIGS = {
    "multidiffusion": CDGSConfig(method="multidiffusion", num_candidates=1),
    "resample": CDGSConfig(method="resample", num_candidates=1),
    "cdgs (paper)": CDGSConfig.paper_panorama(),  # parallel windows, U_T=10, B=10, P=T/2
    "cdgs": CDGSConfig(),  # the default: windows in sequence, B=4, pruned after every window
}
for method, config in CONFIGS.items():
    candidates = config.population
    scheduler = DDIMScheduler(beta_schedule="squaredcos_cap_v2", clip_sample=False)
    scheduler.set_timesteps(50)
    chain = ToyChain(horizon=10)
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(candidates, 10, generator=generator, dtype=torch.float64)
    result = guided_search(
        chain.denoiser(scheduler.alphas_cumprod),
        noise,
        ResamplingScheduler(scheduler),
        chain.compositor(),
        config.replace(eta=1.0),
        generator=generator,
        anchors=chain.anchors(),
    )
    plan = result.latents[0]
    print(f"{method:<15} coherent={bool(chain.success(plan[None]))}  " + " ".join(f"{v:+.2f}" for v in plan))
