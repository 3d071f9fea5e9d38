"""Continue a clip, and pin keyframes, on the bundled demo video model (offline).

``video=`` takes the frames to continue (4k+1 of them: the causal VAE's first latent is one frame, every later one
four); ``keyframes={frame: image}`` fixes a latent at frame 0 or a multiple of 4. With a real checkpoint:
``CDGSLongVideoPipeline.from_pretrained("zai-org/CogVideoX-2b")(prompt, video=frames, num_frames=349)``.
"""

import torch
from diffusers.utils import export_to_video

from cdgs_gen.synthetic import VideoWorld, load_demo_video

pipe = load_demo_video()
clip = VideoWorld().sample("blue", 4, generator=torch.Generator().manual_seed(0)).float()  # 4 latent frames
frames = ((pipe.vae.decode(clip.permute(0, 2, 1, 3, 4)).sample[0].permute(1, 0, 2, 3) + 1) / 2).clamp(0, 1)
common = dict(num_frames=97, guidance_scale=1.0, max_sequence_length=32, generator=torch.Generator().manual_seed(1))
continued = pipe("a subject moving", video=frames, **common)  # the 13 given frames, then 84 more
export_to_video(continued.frames[0], "continue_video.mp4", fps=8)
keyed = pipe("a subject moving", keyframes={0: frames[0], 48: frames[12]}, **common)
export_to_video(keyed.frames[0], "keyframes_video.mp4", fps=8)
print("saved continue_video.mp4 and keyframes_video.mp4:", len(continued.frames[0]), "frames each")
