"""Stream a long video to an MP4 with flat memory (offline, on the bundled demo video model).

``frame_sink`` receives each chunk's frames as soon as they are final; the pipeline never holds the whole video.
The CLI does the same with ``cdgs-gen video --stream``.
"""

import imageio.v2 as imageio
import numpy as np
import torch

from cdgs_gen.synthetic import load_demo_video

pipe = load_demo_video()
writer = imageio.get_writer("stream_video.mp4", fps=8, codec="libx264", macro_block_size=1)
written = [0]


def sink(frames):  # (F, H, W, 3) floats in [0, 1]
    for frame in frames:
        writer.append_data((frame * 255).round().astype(np.uint8))
    written[0] += len(frames)


out = pipe(
    "a red subject moving",
    num_frames=193,
    guidance_scale=1.0,
    max_sequence_length=32,
    frame_sink=sink,
    generator=torch.Generator().manual_seed(0),
)
writer.close()
print("streamed", written[0], "frames to stream_video.mp4; evaluations:", out.window_evaluations)
