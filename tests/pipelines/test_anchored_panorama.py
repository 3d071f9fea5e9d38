"""Panorama outpainting: ``image=`` / ``image_position=`` hold the image's VAE latents fixed while the rest is
generated around it, in both panorama pipelines, every method, one or several images, 360-degree panoramas."""

import numpy as np
import PIL.Image
import pytest
import torch

from cdgs_gen.pipelines.panorama_body import vae_encode
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
from cdgs_gen.pipelines.pipeline_cdgs_panorama_xl import CDGSPanoramaXLPipeline
from cdgs_gen.synthetic import PanoramaWorld, load_demo_panorama
from cdgs_gen.testing.tiny_components import tiny_sd_components, tiny_sdxl_components


@pytest.fixture(scope="module")
def demo():
    pipe = load_demo_panorama()
    pipe.set_progress_bar_config(disable=True)
    return pipe


def _scene_image(pipe, style="day", latent_width=16, seed=0):
    """A world scene decoded by the demo VAE: `(3, 64, 8 * latent_width)` in [0, 1]."""
    z = PanoramaWorld().sample(style, latent_width, generator=torch.Generator().manual_seed(seed)).float()
    return (pipe.vae.decode(z).sample[0] + 1) / 2


DEMO = dict(height=64, width=512, num_inference_steps=12, guidance_scale=1.0, output_type="latent")


@pytest.mark.parametrize("method", ["cdgs", "multidiffusion", "sequential", "spotdiffusion", "resample"])
def test_the_anchored_region_is_the_image_latent_exactly(demo, method):
    image = _scene_image(demo)
    out = demo(
        "a wide landscape",
        image=image,
        image_position="center",
        method=method,
        generator=torch.Generator().manual_seed(1),
        **DEMO,
    )
    encoded = vae_encode(demo.vae, image[None] * 2 - 1)[0]
    latent = out.images[0]
    assert torch.equal(latent[:, :, 24:40], encoded)  # (512 - 128) / 2 = 192 px = latent column 24
    assert not torch.equal(latent[:, :, :24], torch.zeros_like(latent[:, :, :24]))


def test_the_decoded_image_region_is_the_users_pixels_and_a_blend_mixes_them_in(demo):
    image = _scene_image(demo, "sunset")
    pixels = (image * 255).round() / 255  # what a user's 8-bit photo holds
    call = dict(image=pixels, image_position=128, **{**DEMO, "output_type": "pt"})
    out = demo("a wide landscape", generator=torch.Generator().manual_seed(2), **call)
    got = out.images[0]
    assert torch.allclose(got[:, :, 128:256], pixels, atol=1e-6)  # the photo itself, not the VAE's round trip
    round_trip = (demo.vae.decode(vae_encode(demo.vae, pixels[None] * 2 - 1)).sample[0] + 1) / 2
    assert (round_trip - pixels).abs().max() > 1e-3  # (which differs from it)
    assert (got[:, :, 120:128] - got[:, :, 128:136]).abs().mean() < 0.1  # no jump where the photo is pasted
    blended = demo("a wide landscape", anchor_blend=16, generator=torch.Generator().manual_seed(2), **call).images[0]
    assert torch.allclose(blended[:, :, 144:240], pixels[:, :, 16:112], atol=1e-6)  # the exact core: the photo
    edge = blended[:, :, 128:136]  # the outer blended latent column: 1/3 the photo, 2/3 what was generated there
    assert (edge - pixels[:, :, :8]).abs().max() > 1e-3


def test_several_images_and_a_360_degree_panorama(demo):
    left, right = _scene_image(demo, "night", 8, seed=3), _scene_image(demo, "night", 8, seed=4)
    out = demo(
        "a wide landscape",
        image=[left, right],
        image_position=[0, 448],
        circular_padding=True,
        generator=torch.Generator().manual_seed(5),
        **DEMO,
    )
    latent = out.images[0]
    assert torch.equal(latent[:, :, :8], vae_encode(demo.vae, left[None] * 2 - 1)[0])
    assert torch.equal(latent[:, :, 56:], vae_encode(demo.vae, right[None] * 2 - 1)[0])


def test_image_types_and_a_lower_image_centred(demo):
    pixels = (_scene_image(demo, "day", 8).permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)  # (64, 64, 3)
    lower = pixels[16:48]  # 32 px high: centred vertically at rows 16..48 (latent 2..6)
    for image in (PIL.Image.fromarray(lower), lower, torch.from_numpy(lower).permute(2, 0, 1).float() / 255):
        out = demo(
            "a wide landscape", image=image, image_position="right", generator=torch.Generator().manual_seed(0), **DEMO
        )
        encoded = vae_encode(demo.vae, torch.from_numpy(lower).permute(2, 0, 1)[None].float() / 255 * 2 - 1)[0]
        assert torch.allclose(out.images[0][:, 2:6, 56:], encoded, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(image=torch.rand(3, 128, 64)), r"`image` is 128 px high, taller than the panorama \(height=64\)"),
        (dict(image=torch.rand(3, 64, 60)), r"`image` is 64x60 px, not on the latent grid"),
        (dict(image=torch.rand(3, 64, 64), image_position=480), r"`image_position` 480 px .* in \[0, 448\]"),
        (dict(image=torch.rand(3, 64, 64), image_position=-8), r"`image_position` -8 px"),
        (dict(image=torch.rand(3, 64, 64), image_position=12), r"`image_position` 12 px .* multiple of 8"),
        (dict(image=torch.rand(3, 64, 64), image_position="middle"), r"`image_position` 'middle' must be"),
        (dict(image=[torch.rand(3, 64, 64)] * 2, image_position=[0, 32]), r"image 0 .* and image 1 .* overlap"),
        (dict(image=[torch.rand(3, 64, 64)] * 2), r"`image_position` is needed for 2 images"),
        (dict(image=[torch.rand(3, 64, 64)] * 2, image_position=[0]), r"one position per image \(2\), got 1"),
        (dict(image_position="left"), r"`image_position` 'left' was given without an `image`"),
        (dict(image=torch.rand(3, 64, 64) * 2), r"`image` values must lie in \[0, 1\]"),
        (dict(image="photo.png"), r"`image` must be a PIL image, an \(H, W, 3\) array or a \(3, H, W\) tensor"),
    ],
)
def test_bad_images_and_positions_are_refused_before_any_work(demo, kwargs, match):
    with pytest.raises(ValueError, match=match):
        demo("a wide landscape", **DEMO, **kwargs)


def test_stable_diffusion_and_sdxl_pipelines_encode_with_their_vae(tmp_path):
    sd = CDGSPanoramaPipeline(**tiny_sd_components(tmp_path / "sd"))
    sd.set_progress_bar_config(disable=True)
    image = torch.rand(3, 64, 64, generator=torch.Generator().manual_seed(0))
    out = sd(
        "a lake",
        height=64,
        width=192,
        num_inference_steps=3,
        output_type="latent",
        image=image,
        image_position=64,
        generator=torch.Generator().manual_seed(0),
    )
    expected = vae_encode(sd.vae, image[None] * 2 - 1)[0]
    assert torch.equal(out.images[0][:, :, 8:16], expected)  # SD: posterior mode x scaling_factor
    xl = CDGSPanoramaXLPipeline(**tiny_sdxl_components(tmp_path / "xl"))
    xl.set_progress_bar_config(disable=True)
    xl_out = xl(
        "a lake",
        height=64,
        width=256,
        num_inference_steps=3,
        output_type="latent",
        image=image,
        image_position="left",
        generator=torch.Generator().manual_seed(0),
    )
    assert torch.equal(xl_out.images[0][:, :, :8], vae_encode(xl.vae, image[None] * 2 - 1)[0])


def test_anchor_blend_re_renders_the_images_border_and_keeps_the_rest_exact(demo):
    image = _scene_image(demo, "day")
    call = dict(image=image, image_position="center", generator=torch.Generator().manual_seed(3), **DEMO)
    held = demo("a wide landscape", **call).images[0]
    call["generator"] = torch.Generator().manual_seed(3)
    blended = demo("a wide landscape", anchor_blend=16, **call).images[0]  # 2 latent columns on each side
    encoded = vae_encode(demo.vae, image[None] * 2 - 1)[0]
    assert torch.equal(held[:, :, 24:40], encoded)
    assert torch.equal(blended[:, :, 26:38], encoded[:, :, 2:-2])  # deeper than the blend: the image's latents
    for cols in (slice(24, 26), slice(38, 40)):  # the blend on both sides: re-rendered, no longer the image's
        assert (blended[:, :, cols] - held[:, :, cols]).abs().max() > 1e-3
    assert (blended[:, :, cols] - encoded[:, :, -2:]).abs().max() < 0.5  # ...but still near it (held early on)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(anchor_blend=-8), r"`anchor_blend` must be an int >= 0 px, a multiple of 8 .*got -8"),
        (dict(anchor_blend=12), r"`anchor_blend` must be an int >= 0 px, a multiple of 8 .*got 12"),
        (dict(anchor_blend=8, image=None), r"`anchor_blend`=8 was given without an anchor"),
        (dict(anchor_blend=64), r"`anchor_blend` 64 px must be at most 56 here: the smallest anchor is 128 px"),
        (dict(anchor_blend=8, method="sequential"), r"`anchor_blend` is re-rendered by a parallel composition"),
    ],
)
def test_a_bad_anchor_blend_is_refused_in_one_line(demo, kwargs, match):
    call = dict(image=_scene_image(demo), image_position="left", **DEMO)
    call.update(kwargs)
    if call["image"] is None:
        call.pop("image_position")
    with pytest.raises(ValueError, match=match):
        demo("a wide landscape", **call)
