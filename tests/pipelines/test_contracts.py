"""Pins the signatures of every parent method and scheduler internal the package relies on (private ones too).

A diffusers upgrade that changes one of these fails here, by name, instead of deep inside a generation.
"""

import inspect

import pytest
from diffusers import (
    CogVideoXDPMScheduler,
    CogVideoXPipeline,
    CogVideoXTransformer3DModel,
    DDIMScheduler,
    DiffusionPipeline,
    DPMSolverMultistepScheduler,
    EulerDiscreteScheduler,
    StableDiffusionPipeline,
    StableDiffusionXLPipeline,
)
from diffusers.pipelines.stable_diffusion.pipeline_stable_diffusion import rescale_noise_cfg
from diffusers.utils.torch_utils import randn_tensor


def _params(fn):
    return list(inspect.signature(fn).parameters)


@pytest.mark.parametrize(
    "fn,expected",
    [
        (
            StableDiffusionPipeline.check_inputs,
            [
                "self",
                "prompt",
                "height",
                "width",
                "callback_steps",
                "negative_prompt",
                "prompt_embeds",
                "negative_prompt_embeds",
                "ip_adapter_image",
                "ip_adapter_image_embeds",
                "callback_on_step_end_tensor_inputs",
            ],
        ),
        (
            StableDiffusionPipeline.encode_prompt,
            [
                "self",
                "prompt",
                "device",
                "num_images_per_prompt",
                "do_classifier_free_guidance",
                "negative_prompt",
                "prompt_embeds",
                "negative_prompt_embeds",
                "lora_scale",
                "clip_skip",
            ],
        ),
        (
            StableDiffusionPipeline.prepare_latents,
            [
                "self",
                "batch_size",
                "num_channels_latents",
                "height",
                "width",
                "dtype",
                "device",
                "generator",
                "latents",
            ],
        ),
        (StableDiffusionPipeline.run_safety_checker, ["self", "image", "device", "dtype"]),
        (
            StableDiffusionXLPipeline.check_inputs,
            [
                "self",
                "prompt",
                "prompt_2",
                "height",
                "width",
                "callback_steps",
                "negative_prompt",
                "negative_prompt_2",
                "prompt_embeds",
                "negative_prompt_embeds",
                "pooled_prompt_embeds",
                "negative_pooled_prompt_embeds",
                "ip_adapter_image",
                "ip_adapter_image_embeds",
                "callback_on_step_end_tensor_inputs",
            ],
        ),
        (
            StableDiffusionXLPipeline.encode_prompt,
            [
                "self",
                "prompt",
                "prompt_2",
                "device",
                "num_images_per_prompt",
                "do_classifier_free_guidance",
                "negative_prompt",
                "negative_prompt_2",
                "prompt_embeds",
                "negative_prompt_embeds",
                "pooled_prompt_embeds",
                "negative_pooled_prompt_embeds",
                "lora_scale",
                "clip_skip",
            ],
        ),
        (
            StableDiffusionXLPipeline._get_add_time_ids,
            ["self", "original_size", "crops_coords_top_left", "target_size", "dtype", "text_encoder_projection_dim"],
        ),
        (
            StableDiffusionXLPipeline.prepare_latents,
            [
                "self",
                "batch_size",
                "num_channels_latents",
                "height",
                "width",
                "dtype",
                "device",
                "generator",
                "latents",
            ],
        ),
        (
            CogVideoXPipeline.check_inputs,
            [
                "self",
                "prompt",
                "height",
                "width",
                "negative_prompt",
                "callback_on_step_end_tensor_inputs",
                "prompt_embeds",
                "negative_prompt_embeds",
            ],
        ),
        (
            CogVideoXPipeline.encode_prompt,
            [
                "self",
                "prompt",
                "negative_prompt",
                "do_classifier_free_guidance",
                "num_videos_per_prompt",
                "prompt_embeds",
                "negative_prompt_embeds",
                "max_sequence_length",
                "device",
                "dtype",
            ],
        ),
        (
            CogVideoXPipeline.prepare_latents,
            [
                "self",
                "batch_size",
                "num_channels_latents",
                "num_frames",
                "height",
                "width",
                "dtype",
                "device",
                "generator",
                "latents",
            ],
        ),
        (CogVideoXPipeline.decode_latents, ["self", "latents"]),
        (CogVideoXPipeline._prepare_rotary_positional_embeddings, ["self", "height", "width", "num_frames", "device"]),
        (DiffusionPipeline.progress_bar, ["self", "iterable", "total"]),
        (DiffusionPipeline.maybe_free_model_hooks, ["self"]),
        (rescale_noise_cfg, ["noise_cfg", "noise_pred_text", "guidance_rescale"]),
        (randn_tensor, ["shape", "generator", "device", "dtype", "layout"]),
        (
            CogVideoXDPMScheduler.step,
            [
                "self",
                "model_output",
                "old_pred_original_sample",
                "timestep",
                "timestep_back",
                "sample",
                "eta",
                "use_clipped_model_output",
                "generator",
                "variance_noise",
                "return_dict",
            ],
        ),
        (
            DDIMScheduler.step,
            [
                "self",
                "model_output",
                "timestep",
                "sample",
                "eta",
                "use_clipped_model_output",
                "generator",
                "variance_noise",
                "return_dict",
            ],
        ),
    ],
    ids=lambda v: getattr(v, "__qualname__", None),
)
def test_parent_signatures(fn, expected):
    assert _params(fn) == expected


def test_cogvideox_transformer_takes_the_keywords_we_pass():
    params = set(_params(CogVideoXTransformer3DModel.forward))
    assert {
        "hidden_states",
        "encoder_hidden_states",
        "timestep",
        "image_rotary_emb",
        "attention_kwargs",
        "return_dict",
    } <= params
    for name in ("guidance_scale", "attention_kwargs", "_execution_device"):
        assert isinstance(inspect.getattr_static(CogVideoXPipeline, name, None), property), name


def test_parent_properties_and_scheduler_internals_exist():
    for name in (
        "do_classifier_free_guidance",
        "guidance_scale",
        "guidance_rescale",
        "clip_skip",
        "cross_attention_kwargs",
        "_execution_device",
    ):
        assert isinstance(inspect.getattr_static(StableDiffusionPipeline, name, None), property), name
    euler = EulerDiscreteScheduler()
    euler.set_timesteps(4)
    assert hasattr(euler, "_step_index") and hasattr(euler, "sigmas")
    dpm = DPMSolverMultistepScheduler()
    dpm.set_timesteps(4)
    for attr in ("_step_index", "model_outputs", "lower_order_nums", "sigmas"):
        assert hasattr(dpm, attr), attr
    ddim = DDIMScheduler()
    ddim.set_timesteps(4)
    assert hasattr(ddim, "final_alpha_cumprod") and hasattr(ddim, "alphas_cumprod")


def test_flow_parents_and_schedulers_have_what_the_flow_pipelines_use():
    """FluxPipeline's packing helpers and encode_prompt / check_inputs, StableDiffusion3Pipeline's, the transformers'
    keywords, and the flow schedulers' internals the resampling adapters set or reset."""
    from diffusers import (
        FlowMatchEulerDiscreteScheduler,
        FluxPipeline,
        FluxTransformer2DModel,
        SD3Transformer2DModel,
        StableDiffusion3Pipeline,
        UniPCMultistepScheduler,
    )

    for name in ("_pack_latents", "_unpack_latents", "_prepare_latent_image_ids"):
        assert isinstance(inspect.getattr_static(FluxPipeline, name), staticmethod), name
    assert _params(FluxPipeline.encode_prompt)[:8] == [
        "self",
        "prompt",
        "prompt_2",
        "device",
        "num_images_per_prompt",
        "prompt_embeds",
        "pooled_prompt_embeds",
        "max_sequence_length",
    ]
    assert _params(FluxPipeline.check_inputs)[-1] == "max_sequence_length"
    assert _params(StableDiffusion3Pipeline.check_inputs)[-1] == "max_sequence_length"
    assert {"do_classifier_free_guidance", "clip_skip", "joint_attention_kwargs"} <= {
        n
        for n in dir(StableDiffusion3Pipeline)
        if isinstance(inspect.getattr_static(StableDiffusion3Pipeline, n), property)
    }
    flux = set(_params(FluxTransformer2DModel.forward))
    assert {"hidden_states", "timestep", "guidance", "pooled_projections", "encoder_hidden_states", "txt_ids",
            "img_ids", "joint_attention_kwargs", "return_dict"} <= flux  # fmt: skip
    sd3 = set(_params(SD3Transformer2DModel.forward))
    assert {
        "hidden_states",
        "timestep",
        "encoder_hidden_states",
        "pooled_projections",
        "joint_attention_kwargs",
    } <= sd3
    euler = FlowMatchEulerDiscreteScheduler()
    euler.set_timesteps(4)
    assert hasattr(euler, "_step_index") and len(euler.sigmas) == 5 and float(euler.sigmas[-1]) == 0.0
    unipc = UniPCMultistepScheduler(use_flow_sigmas=True, prediction_type="flow_prediction")
    unipc.set_timesteps(4)
    for attr in ("_step_index", "model_outputs", "timestep_list", "lower_order_nums", "last_sample", "sigmas"):
        assert hasattr(unipc, attr), attr
