"""The SDXL panorama pipeline end to end on tiny random-weight components (offline; the picture is noise).

With a real checkpoint: ``CDGSPanoramaXLPipeline.from_pretrained("stabilityai/stable-diffusion-xl-base-1.0",
torch_dtype=torch.float16).to("cuda")(prompt, height=1024, width=4096, method="cdgs")``.
"""

import tempfile
from pathlib import Path

import torch

from cdgs_gen.pipelines.pipeline_cdgs_panorama_xl import CDGSPanoramaXLPipeline
from cdgs_gen.testing.tiny_components import tiny_sdxl_components

with tempfile.TemporaryDirectory() as tmp:
    pipe = CDGSPanoramaXLPipeline(**tiny_sdxl_components(Path(tmp)), add_watermarker=False)
out = pipe(
    ["a harbour at dawn", "a harbour at noon", "a harbour at dusk"],
    prompt_layout="width",
    height=128,
    width=768,
    num_inference_steps=10,
    stride=8,
    method="cdgs",
    num_candidates=4,
    max_resample=3,
    generator=torch.Generator().manual_seed(0),
    return_history=True,
)
out.images[0].save("panorama_xl_tiny.png")
print("scores:", out.scores.tolist(), "pruned steps:", [r.step for r in out.history if r.pruned])
