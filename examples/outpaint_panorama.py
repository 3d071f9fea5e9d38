"""Extend a picture into a panorama around it (offline, on the bundled demo model).

The "photo" here is a scene of the demo world's night style; a real user passes any image whose sides are multiples
of 8 px. Its VAE latents are held fixed while CDGS generates the rest around it: the middle of the output is the
photo (up to the VAE round trip), the rest continues it. With a real checkpoint:
``CDGSPanoramaPipeline.from_pretrained("stabilityai/stable-diffusion-2-base")(prompt, image=photo,
image_position="center", width=4608)``; ``circular_padding=True`` makes it a 360-degree panorama.
"""

import torch

from cdgs_gen.synthetic import PanoramaWorld, load_demo_panorama

pipe = load_demo_panorama()
scene = PanoramaWorld().sample("night", 16, generator=torch.Generator().manual_seed(0)).float()
photo = ((pipe.vae.decode(scene).sample[0] + 1) / 2).clamp(0, 1)  # (3, 64, 128) in [0, 1]
out = pipe(
    "a wide landscape panorama",  # names no style: only the photo decides it
    image=photo,
    image_position="center",
    height=64,
    width=512,
    guidance_scale=1.0,
    generator=torch.Generator().manual_seed(1),
)
out.images[0].save("outpaint_panorama.png")
print("saved outpaint_panorama.png", out.images[0].size, "evaluations:", out.window_evaluations)
