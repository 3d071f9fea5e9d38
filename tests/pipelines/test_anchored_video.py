"""Video continuation and keyframes: ``video=`` / ``image=`` / ``keyframes=`` hold latent frames fixed (the causal
VAE's first-latent rule respected) while the rest of the video is generated around them."""

import numpy as np
import PIL.Image
import pytest
import torch

from cdgs_gen.synthetic import VideoWorld, load_demo_video


@pytest.fixture(scope="module")
def demo():
    pipe = load_demo_video()
    pipe.set_progress_bar_config(disable=True)
    return pipe


RUN = dict(num_frames=49, num_inference_steps=8, guidance_scale=1.0, output_type="latent", max_sequence_length=32)


def _clip(pipe, subject="red", latent_frames=4, seed=0):
    """A world clip decoded by the demo VAE: `(4 (latent_frames - 1) + 1, 3, 64, 64)` frames in [0, 1]."""
    z = VideoWorld().sample(subject, latent_frames, generator=torch.Generator().manual_seed(seed)).float()
    video = pipe.vae.decode(z.permute(0, 2, 1, 3, 4)).sample[0].permute(1, 0, 2, 3)
    return ((video + 1) / 2).clamp(0, 1)


def _encode(pipe, frames):
    """The latent frames the pipeline holds for these pixel frames: `(F_latent, 3, 8, 8)`."""
    clip = (frames * 2 - 1).permute(1, 0, 2, 3)[None]
    return pipe.vae.encode(clip).latent_dist.mode()[0].permute(1, 0, 2, 3) * pipe.vae_scaling_factor_image


@pytest.mark.parametrize("method", ["cdgs", "multidiffusion", "sequential"])
def test_a_continued_video_keeps_its_frames_exactly(demo, method):
    frames = _clip(demo)  # 13 frames = latents 0..3
    out = demo("a subject moving", video=frames, method=method, generator=torch.Generator().manual_seed(1), **RUN)
    latent = out.frames[0]
    assert latent.shape == (13, 3, 8, 8)
    assert torch.equal(latent[:4], _encode(demo, frames))
    assert not torch.allclose(latent[4:], torch.zeros_like(latent[4:]))


def test_an_image_is_the_first_frame_and_keyframes_hold_their_latent(demo):
    frames = _clip(demo, "blue", 7, seed=2)  # 25 frames
    first = PIL.Image.fromarray((frames[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    out = demo("a subject moving", image=first, generator=torch.Generator().manual_seed(0), **RUN)
    pixels = torch.from_numpy(np.asarray(first)).permute(2, 0, 1)[None].float() / 255
    assert torch.allclose(out.frames[0][0], _encode(demo, pixels)[0], atol=1e-6)
    # a keyframe at frame 24 is latent 6: the image held still over frames 21..24 (a still 5-frame clip's last latent)
    key = frames[24]
    out = demo(
        "a subject moving", keyframes={0: frames[0], 24: key}, generator=torch.Generator().manual_seed(0), **RUN
    )
    still = _encode(demo, key[None].expand(5, -1, -1, -1))
    assert torch.equal(out.frames[0][6], still[-1])
    assert torch.equal(out.frames[0][0], _encode(demo, frames[:1])[0])
    decoded = demo(
        "a subject moving",
        keyframes={24: key},
        generator=torch.Generator().manual_seed(0),
        **{**RUN, "output_type": "pt"},
    )
    assert torch.allclose(decoded.frames[0][24], key, atol=2e-3)  # the keyframe itself comes back at its frame


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(video=torch.rand(12, 3, 64, 64)), r"`video` has 12 frames; the causal VAE needs 4k\+1 .* Trim it to 9"),
        (dict(video=torch.rand(53, 3, 64, 64)), r"`video` has 53 frames, more than `num_frames`=49"),
        (dict(video=torch.rand(5, 3, 32, 64)), r"`video` frames are 32x64 px; the video is 64x64"),
        (dict(video=torch.rand(5, 3, 64, 64), image=torch.rand(3, 64, 64)), r"either `video` .* or `image`"),
        (dict(keyframes={10: torch.rand(3, 64, 64)}), r"`keyframes` frame 10 is not on the latent grid.*8 or 12"),
        (dict(keyframes={49: torch.rand(3, 64, 64)}), r"`keyframes` index 49 must be an int frame in \[0, 48\]"),
        (dict(keyframes=[torch.rand(3, 64, 64)]), r"`keyframes` must be a non-empty dict"),
        (
            dict(video=torch.rand(9, 3, 64, 64), keyframes={8: torch.rand(3, 64, 64)}),
            r"`keyframes` frame 8 \(latent 2\) is already fixed",
        ),
        (dict(image=torch.rand(3, 64, 64) + 1), r"`image\[0\]` values must lie in \[0, 1\]"),
    ],
)
def test_bad_videos_and_keyframes_are_refused_before_any_work(demo, kwargs, match):
    with pytest.raises(ValueError, match=match):
        demo("a subject moving", **RUN, **kwargs)


def _streamed(pipe, **kwargs):
    chunks = []
    out = pipe(frame_sink=chunks.append, **kwargs)
    return out, chunks


def _latents_of(pipe, frames):
    """The latent frames behind streamed frames: the demo VAE's encode inverts its frames 4k exactly."""
    pixels = torch.from_numpy(frames[::4]).permute(0, 3, 1, 2).float() * 2 - 1
    return torch.stack([pipe.vae.encode(p[None, :, None]).latent_dist.mode()[0, :, 0] for p in pixels])


def test_streaming_writes_every_frame_once_in_chunks_and_stays_coherent(demo):
    from cdgs_gen.eval.benchmarks.world_grid import WORLDS
    from cdgs_gen.synthetic import check_coherence, nll_threshold

    kwargs = {**RUN, "num_frames": 97, "num_inference_steps": 12}
    kwargs.pop("output_type")
    out, chunks = _streamed(demo, prompt="a red subject moving", generator=torch.Generator().manual_seed(0), **kwargs)
    # chunks of 8 latent frames (two 4-frame windows) overlapping by window - stride = 2: 29 + 24 + 24 + 20 frames
    assert [c.shape[0] for c in chunks] == [29, 24, 24, 20] and out.frames is None
    assert sum(out.window_evaluations.values()) > 0
    latent = _latents_of(demo, np.concatenate(chunks)).double()
    assert latent.shape[0] == 25
    world = VideoWorld()
    spec = WORLDS["video"]
    report = check_coherence(
        world, latent, 0, spec["window"], spec["stride"], nll_threshold(world, spec["window"]) + 0.5
    )
    assert report.coherent and set(report.styles) == {"red"}


def test_a_streamed_video_can_continue_a_clip(demo):
    frames = _clip(demo, "green", 4, seed=7)  # 13 frames = 4 latents, fewer than a chunk's 8
    kwargs = {**RUN, "num_frames": 65}
    kwargs.pop("output_type")
    _, chunks = _streamed(
        demo, prompt="a subject moving", video=frames, generator=torch.Generator().manual_seed(1), **kwargs
    )
    streamed = np.concatenate(chunks)
    assert streamed.shape[0] == 65
    assert torch.allclose(_latents_of(demo, streamed[:13]), _encode(demo, frames), atol=2e-6)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(frame_sink="out.mp4"), r"`frame_sink` must be callable"),
        (dict(prompt=["a", "b"]), r"streaming makes one video: one prompt and `num_videos_per_prompt`=1, got 2"),
        (dict(num_videos_per_prompt=2, num_candidates=2), r"streaming makes one video"),
        (dict(prompt=["a", "b"], prompt_layout="time"), r"`prompt_layout`='time' is not offered when streaming"),
        (dict(latents=torch.zeros(4, 13, 3, 8, 8)), r"`latents` cannot be given when streaming"),
        (dict(keyframes={8: torch.rand(3, 64, 64)}), r"`keyframes` are not offered when streaming"),
        (dict(stream_chunk_frames=14), r"`stream_chunk_frames` must be of the form 4k\+1"),
        (dict(stream_chunk_frames=13), r"`stream_chunk_frames` must give more latent frames than one window \(4\)"),
        (dict(video=torch.rand(29, 3, 64, 64)), r"`video` fills 8 latent frames, not fewer than one stream chunk"),
    ],
)
def test_bad_streaming_arguments_are_refused(demo, kwargs, match):
    call = {**RUN, "prompt": "a subject moving", "frame_sink": lambda frames: None}
    call.pop("output_type")
    call.update(kwargs)
    with pytest.raises(ValueError, match=match):
        demo(**call)
    if "frame_sink" not in kwargs:
        with pytest.raises(ValueError, match=r"`stream_chunk_frames` only applies when streaming"):
            demo("a subject moving", **RUN, stream_chunk_frames=33)


def test_anchor_blend_re_renders_the_clips_last_frames_and_keeps_the_rest(demo):
    frames = _clip(demo, "red", 5, seed=4)  # 17 frames = latents 0..4
    held = demo("a subject moving", video=frames, generator=torch.Generator().manual_seed(2), **RUN).frames[0]
    blended = demo(
        "a subject moving", video=frames, anchor_blend=8, generator=torch.Generator().manual_seed(2), **RUN
    ).frames[0]
    encoded = _encode(demo, frames)
    assert torch.equal(held[:5], encoded)
    assert torch.equal(blended[:3], encoded[:3])  # two latent frames blended: latents 3 and 4
    assert (blended[3:5] - encoded[3:5]).abs().max() > 1e-3


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(anchor_blend=2), r"`anchor_blend` must be an int >= 0 frames, a multiple of 4 .*got 2"),
        (dict(anchor_blend=4, image=torch.rand(3, 64, 64)), r"`anchor_blend` 4 frames must be at most 0 here"),
        (dict(anchor_blend=8, video=torch.rand(13, 3, 64, 64)), r"`anchor_blend` 8 frames must be at most 4 here"),
        (dict(anchor_blend=4), r"`anchor_blend`=4 was given without an anchor"),
    ],
)
def test_a_bad_anchor_blend_is_refused(demo, kwargs, match):
    with pytest.raises(ValueError, match=match):
        demo("a subject moving", **RUN, **kwargs)


def test_anchor_blend_is_refused_when_streaming(demo):
    call = {**RUN, "prompt": "a subject moving", "frame_sink": lambda frames: None}
    call.pop("output_type")
    with pytest.raises(ValueError, match=r"`anchor_blend` does not apply when streaming"):
        demo(**call, video=torch.rand(5, 3, 64, 64), anchor_blend=4)


def test_the_decoded_anchored_frames_are_the_users_and_a_blend_mixes_them_in(demo):
    frames = (_clip(demo, "green", 4, seed=5) * 255).round() / 255  # 13 frames, as an 8-bit clip holds them
    call = dict(video=frames, **{**RUN, "output_type": "pt"})
    got = demo("a subject moving", generator=torch.Generator().manual_seed(3), **call).frames[0]  # (49, 3, H, W)
    assert torch.allclose(got[:13], frames, atol=1e-6)  # the clip itself, not the VAE's round trip
    blended = demo("a subject moving", anchor_blend=4, generator=torch.Generator().manual_seed(3), **call).frames[0]
    assert torch.allclose(blended[:9], frames[:9], atol=1e-6)  # latents 0..2 exact: frames 0..8
    assert (blended[9:13] - frames[9:13]).abs().max() > 1e-3  # latent 3 (frames 9..12): half the clip's, half new
    key = frames[0]
    out = demo("a subject moving", keyframes={24: key}, generator=torch.Generator().manual_seed(0), **call).frames[0]
    assert torch.allclose(out[21:25], key.expand(4, -1, -1, -1), atol=1e-6)  # held over the frames its latent is


def test_the_default_guides_the_windows_that_hold_the_image_and_logs_that_price(caplog):
    """An image-to-video start on the smooth world (exact score): the default guides the image's window by
    reconstruction (w_r = 4), replacement elsewhere, and the logged plan counts it; the frame after the image moves
    less from it than under replacement on every seed (the world's own step is about 0.002)."""
    import logging

    from cdgs_gen import CDGSConfig

    pipe = load_demo_video(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    world = VideoWorld().smooth()
    steps = []
    for seed in range(2):
        z = world.sample("red", 4, generator=torch.Generator().manual_seed(seed)).float()
        image = ((pipe.vae.decode(z.permute(0, 2, 1, 3, 4)).sample[0, :, 0] + 1) / 2).clamp(0, 1)
        outs = []
        for held_positions in ("anchored", "replace"):
            caplog.clear()
            with caplog.at_level(logging.INFO, logger="cdgs_gen"):
                out = pipe(
                    "a subject moving",
                    image=image,
                    search=CDGSConfig.video(held_positions=held_positions),
                    generator=torch.Generator().manual_seed(seed),
                    **RUN,
                )
            planned = [r.cdgs_cost for r in caplog.records if hasattr(r, "cdgs_cost")]
            assert planned and planned[-1].total == sum(out.window_evaluations.values())
            assert ("guidance" in out.window_evaluations) == (held_positions == "anchored")
            outs.append(out.frames[0])
        assert torch.equal(outs[0][0], outs[1][0])  # the image's latent, exactly, in both
        steps.append([float((x[1] - x[0]).square().mean()) for x in outs])
    assert all(guided < replaced for guided, replaced in steps), steps
    assert sum(g for g, _ in steps) < sum(r for _, r in steps) / 5, steps


def test_the_weight_schedule_reaches_the_pipeline_for_the_same_evaluations():
    """``reconstruction_schedule`` acts in the pipeline's anchored call: the rising weight (default) and the constant
    one return different continuations of the same image, each with the image's latent exact, for the same count."""
    from cdgs_gen import CDGSConfig

    pipe = load_demo_video(world="smooth")
    pipe.set_progress_bar_config(disable=True)
    z = VideoWorld().smooth().sample("red", 4, generator=torch.Generator().manual_seed(0)).float()
    image = ((pipe.vae.decode(z.permute(0, 2, 1, 3, 4)).sample[0, :, 0] + 1) / 2).clamp(0, 1)
    outs = {}
    for schedule in ("rising", "constant"):
        search = CDGSConfig.video(reconstruction_schedule=schedule)
        outs[schedule] = pipe(
            "a subject moving", image=image, search=search, generator=torch.Generator().manual_seed(0), **RUN
        )
    rising, constant = outs["rising"], outs["constant"]
    assert CDGSConfig.video().reconstruction_schedule == "rising"
    assert rising.window_evaluations == constant.window_evaluations
    assert torch.equal(rising.frames[0][0], constant.frames[0][0])  # the image's frame, held in both
    assert (rising.frames[0][1:] - constant.frames[0][1:]).abs().max() > 1e-3
