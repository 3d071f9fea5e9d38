"""Tiny FLUX.2 components ([dev] and [klein]) built in-process from diffusers' fast-test configs: the transformer and
VAE (one latent channel, 1 px per latent px; the VAE's batch-norm statistics set away from the identity so that the
(de)normalisation is exercised), a Qwen3 ([klein]) or Mistral 3 ([dev], behind a Pixtral processor) text encoder over
a locally built tokenizer (no hub)."""

import torch

from cdgs_gen.testing.tiny_qwen_components import build_qwen_tokenizer

# a chat format for the [dev] processor: the system and user texts of FLUX.2's messages, in order
FLUX2_CHAT_TEMPLATE = (
    "{% for message in messages %}[{{ message['role'] }}]{% for part in message['content'] %}"
    "{% if part['type'] == 'text' %}{{ part['text'] }}{% endif %}{% endfor %}[/{{ message['role'] }}]{% endfor %}"
)


def flux2_scheduler():
    """The scheduler diffusers' FLUX.2 conversion script ships (FLUX.1-dev's): dynamic shifting; the pipelines
    compute the shift ``mu`` themselves (``compute_empirical_mu``)."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    return FlowMatchEulerDiscreteScheduler(
        num_train_timesteps=1000,
        shift=3.0,
        use_dynamic_shifting=True,
        base_shift=0.5,
        max_shift=1.15,
        base_image_seq_len=256,
        max_image_seq_len=4096,
    )


def _tiny_flux2_transformer_and_vae(seed: int, joint_attention_dim: int, guidance_embeds: bool):
    from diffusers import AutoencoderKLFlux2, Flux2Transformer2DModel

    torch.manual_seed(seed)
    transformer = Flux2Transformer2DModel(
        patch_size=1,
        in_channels=4,
        num_layers=1,
        num_single_layers=1,
        attention_head_dim=16,
        num_attention_heads=2,
        joint_attention_dim=joint_attention_dim,
        timestep_guidance_channels=256,
        axes_dims_rope=[4, 4, 4, 4],
        guidance_embeds=guidance_embeds,
    )
    torch.manual_seed(seed)
    vae = AutoencoderKLFlux2(
        sample_size=32,
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",),
        up_block_types=("UpDecoderBlock2D",),
        block_out_channels=(4,),
        layers_per_block=1,
        latent_channels=1,
        norm_num_groups=1,
        use_quant_conv=False,
        use_post_quant_conv=False,
    )
    with torch.no_grad():  # batch-norm statistics of a trained VAE, so the (de)normalisation is not the identity
        vae.bn.running_mean.copy_(torch.linspace(-0.3, 0.4, vae.bn.num_features))
        vae.bn.running_var.copy_(torch.linspace(0.5, 2.0, vae.bn.num_features))
    return transformer.eval(), vae.eval()


def tiny_flux2_klein_components(seed: int = 0, is_distilled: bool = False, default_layers: bool = False) -> dict:
    """Tiny FLUX.2 [klein]: diffusers' fast-test transformer (one double and one single block, 4D rotary ids, no
    guidance embedding) and VAE, a two-layer ``Qwen3ForCausalLM`` over the local Qwen-style tokenizer.
    ``is_distilled``: the step-distilled checkpoints (no CFG). ``default_layers``: a 27-layer text encoder, so that the
    parent's default ``text_encoder_out_layers`` (9, 18, 27) apply (the tests pass ``(1,)`` to the two-layer one)."""
    from transformers import Qwen3Config, Qwen3ForCausalLM

    # the stacked hidden states of the chosen layers: 3 x 16 with the defaults
    transformer, vae = _tiny_flux2_transformer_and_vae(seed, 48 if default_layers else 16, guidance_embeds=False)
    config = Qwen3Config(
        intermediate_size=16,
        hidden_size=16,
        num_hidden_layers=27 if default_layers else 2,
        num_attention_heads=2,
        num_key_value_heads=2,
        vocab_size=151936,
        max_position_embeddings=512,
    )
    torch.manual_seed(seed)
    return {
        "scheduler": flux2_scheduler(),
        "text_encoder": Qwen3ForCausalLM(config).eval(),
        "tokenizer": build_qwen_tokenizer(),
        "transformer": transformer,
        "vae": vae,
        "is_distilled": is_distilled,
    }


def build_flux2_processor(max_length: int = 512):
    """FLUX.2 [dev]'s tokenizer is a Pixtral processor (its chat template over the system and user messages): this one
    wraps the local character-level tokenizer (the hub's tiny Mistral processor cannot be downloaded here)."""
    from transformers import PixtralImageProcessor, PixtralProcessor

    return PixtralProcessor(
        image_processor=PixtralImageProcessor(),
        tokenizer=build_qwen_tokenizer(max_length),
        patch_size=16,
        spatial_merge_size=1,
        chat_template=FLUX2_CHAT_TEMPLATE,
        image_token="<unk>",
    )


def tiny_flux2_components(seed: int = 0, default_layers: bool = False) -> dict:
    """Tiny FLUX.2 [dev]: diffusers' fast-test transformer with its guidance embedding, the VAE above, diffusers'
    one-layer ``Mistral3ForConditionalGeneration`` over the local Pixtral processor. ``default_layers``: 30 text
    layers, so that the parent's default ``text_encoder_out_layers`` (10, 20, 30) apply."""
    from transformers import Mistral3Config, Mistral3ForConditionalGeneration

    transformer, vae = _tiny_flux2_transformer_and_vae(seed, 48 if default_layers else 16, guidance_embeds=True)
    config = Mistral3Config(
        text_config={
            "model_type": "mistral",
            "vocab_size": 32000,
            "hidden_size": 16,
            "intermediate_size": 37,
            "max_position_embeddings": 512,
            "num_attention_heads": 4,
            "num_hidden_layers": 30 if default_layers else 1,
            "num_key_value_heads": 2,
            "rms_norm_eps": 1e-05,
            "rope_theta": 1000000000.0,
            "sliding_window": None,
            "bos_token_id": 2,
            "eos_token_id": 3,
            "pad_token_id": 4,
        },
        vision_config={
            "model_type": "pixtral",
            "hidden_size": 16,
            "num_hidden_layers": 1,
            "num_attention_heads": 4,
            "intermediate_size": 37,
            "image_size": 30,
            "patch_size": 6,
            "num_channels": 3,
        },
        bos_token_id=2,
        eos_token_id=3,
        pad_token_id=4,
        model_dtype="mistral3",
        image_seq_length=4,
        vision_feature_layer=-1,
        image_token_index=1,
    )
    torch.manual_seed(seed)
    return {
        "scheduler": flux2_scheduler(),
        "text_encoder": Mistral3ForConditionalGeneration(config).eval(),
        "tokenizer": build_flux2_processor(),
        "transformer": transformer,
        "vae": vae,
    }
