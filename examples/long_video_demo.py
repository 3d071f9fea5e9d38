"""A long video with CDGS on the bundled demo video model (offline), exported to MP4.

With a real checkpoint: ``CDGSLongVideoPipeline.from_pretrained("zai-org/CogVideoX-2b",
torch_dtype=torch.float16).to("cuda")(prompt, num_frames=349, method="cdgs")``.
"""

import torch
from diffusers.utils import export_to_video

from cdgs_gen.synthetic import load_demo_video

pipe = load_demo_video()
out = pipe(
    "a subject moving",
    num_frames=49,
    guidance_scale=1.0,
    method="cdgs",
    num_candidates=10,
    max_sequence_length=32,
    generator=torch.Generator().manual_seed(0),
)
export_to_video(out.frames[0], "long_video_demo.mp4", fps=8)
print("frames:", len(out.frames[0]), "scores:", out.scores.tolist(), "evals:", out.window_evaluations)
