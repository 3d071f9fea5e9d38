"""A panorama with CDGS through the Python API, on the bundled demo model (offline, a few seconds on 2 CPU cores).

With a real checkpoint the same code is
``CDGSPanoramaPipeline.from_pretrained("stabilityai/stable-diffusion-2-base", torch_dtype=torch.float16).to("cuda")``
and ``height=512, width=4608``.
"""

import torch

from cdgs_gen.synthetic import load_demo_panorama

pipe = load_demo_panorama()
prompt = "a wide landscape panorama"  # names no style: every style is possible, the case naive composition mixes
for method, candidates in (("multidiffusion", 1), ("cdgs", None)):  # None: the default search's population (4)
    out = pipe(
        prompt,
        height=64,
        width=512,
        guidance_scale=1.0,
        method=method,
        num_candidates=candidates,
        generator=torch.Generator().manual_seed(0),
    )
    out.images[0].save(f"panorama_{method}.png")
    print(method, "score:", None if out.scores is None else out.scores[0].tolist(), "evals:", out.window_evaluations)
