"""Tiny components of the families whose text encoders are Qwen models (Z-Image, Qwen-Image, HunyuanVideo 1.5), built
in-process from diffusers' fast-test configs, with a locally built Qwen-style tokenizer (no hub; FLUX.2 [klein]'s, in
tiny_flux2_components, uses it too)."""

import torch

from cdgs_gen.testing.tiny_components import _tiny_flow_vae

# Qwen's chat format, as Z-Image's and Qwen-Image's prompt encoders apply it (``enable_thinking`` is accepted and
# ignored: the tiny tokenizer has no thinking tokens)
QWEN_CHAT_TEMPLATE = (
    "{% for message in messages %}<|im_start|>{{ message['role'] }}\n{{ message['content'] }}<|im_end|>\n"
    "{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)


def build_qwen_tokenizer(max_length: int = 64):
    """A character-level tokenizer with Qwen's special tokens and chat template, built in-process (no hub): what
    Z-Image's ``Qwen2Tokenizer`` does to a prompt (chat template, then ids and an attention mask), on a small
    vocabulary."""
    import string

    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    specials = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    chars = string.ascii_letters + string.digits + string.punctuation + " \n"
    vocab = {t: i for i, t in enumerate(specials + ["<unk>"] + list(dict.fromkeys(chars)))}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Split("", behavior="isolated")  # one token per character
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="<|endoftext|>",
        eos_token="<|im_end|>",
        unk_token="<unk>",
        additional_special_tokens=specials[1:],
        model_max_length=max_length,
    )
    fast.chat_template = QWEN_CHAT_TEMPLATE
    return fast


def tiny_zimage_components(seed: int = 0) -> dict:
    """Tiny Z-Image: diffusers' fast-test ``ZImageTransformer2DModel`` (patch 2, two layers, one refiner layer) on the
    tiny flow VAE's 4 latent channels, a two-layer ``Qwen3Model`` text encoder over a locally built Qwen-style
    tokenizer, and Z-Image's ``FlowMatchEulerDiscreteScheduler`` (static shift 3, as Z-Image-Turbo ships it)."""
    from diffusers import FlowMatchEulerDiscreteScheduler, ZImageTransformer2DModel
    from transformers import Qwen3Config, Qwen3Model

    tokenizer = build_qwen_tokenizer()
    torch.manual_seed(seed)
    transformer = ZImageTransformer2DModel(
        all_patch_size=(2,),
        all_f_patch_size=(1,),
        in_channels=4,
        dim=32,
        n_layers=2,
        n_refiner_layers=1,
        n_heads=2,
        n_kv_heads=2,
        norm_eps=1e-5,
        qk_norm=True,
        cap_feat_dim=16,
        rope_theta=256.0,
        t_scale=1000.0,
        axes_dims=[8, 4, 4],
        axes_lens=[256, 64, 64],  # diffusers' test has 32: 64 tokens a side is the parent's default 1024-px image
    )
    with torch.no_grad():  # initialised with torch.empty; diffusers' fast tests fix them the same way
        transformer.x_pad_token.copy_(torch.ones_like(transformer.x_pad_token))
        transformer.cap_pad_token.copy_(torch.ones_like(transformer.cap_pad_token))
    config = Qwen3Config(
        hidden_size=16,
        intermediate_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        head_dim=8,
        vocab_size=len(tokenizer),
        max_position_embeddings=512,
    )
    return {
        "transformer": transformer.eval(),
        "vae": _tiny_flow_vae(),
        "text_encoder": Qwen3Model(config).eval(),
        "tokenizer": tokenizer,
        "scheduler": FlowMatchEulerDiscreteScheduler(shift=3.0),
    }


def qwen_image_scheduler():
    """Qwen-Image's scheduler as the checkpoint ships it (scheduler/scheduler_config.json): dynamic exponential shift
    between 0.5 and 0.9 over 256-8192 tokens, stretched to a terminal sigma of 0.02."""
    from diffusers import FlowMatchEulerDiscreteScheduler

    return FlowMatchEulerDiscreteScheduler(
        shift=1.0,
        use_dynamic_shifting=True,
        base_shift=0.5,
        max_shift=0.9,
        base_image_seq_len=256,
        max_image_seq_len=8192,
        time_shift_type="exponential",
        shift_terminal=0.02,
    )


def tiny_qwen_image_components(seed: int = 0) -> dict:
    """Tiny Qwen-Image: diffusers' fast-test ``QwenImageTransformer2DModel`` (patch 2, two layers, 4 latent channels)
    and ``AutoencoderKLQwenImage`` (4 px per latent px), its ``Qwen2_5_VLForConditionalGeneration`` text encoder over
    the locally built Qwen-style tokenizer, and Qwen-Image's real scheduler config."""
    from diffusers import AutoencoderKLQwenImage, QwenImageTransformer2DModel
    from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    torch.manual_seed(seed)
    transformer = QwenImageTransformer2DModel(
        patch_size=2,
        in_channels=16,
        out_channels=4,
        num_layers=2,
        attention_head_dim=16,
        num_attention_heads=3,
        joint_attention_dim=16,
        guidance_embeds=False,
        axes_dims_rope=(8, 4, 4),
    )
    torch.manual_seed(seed)
    vae = AutoencoderKLQwenImage(
        base_dim=24,
        z_dim=4,
        dim_mult=[1, 2, 4],
        num_res_blocks=1,
        temperal_downsample=[False, True],
        latents_mean=[0.0] * 4,
        latents_std=[1.0] * 4,
    )
    torch.manual_seed(seed)
    config = Qwen2_5_VLConfig(
        text_config={
            "hidden_size": 16,
            "intermediate_size": 16,
            "num_hidden_layers": 2,
            "num_attention_heads": 2,
            "num_key_value_heads": 2,
            "rope_scaling": {"mrope_section": [1, 1, 2], "rope_type": "default", "type": "default"},
            "rope_theta": 1000000.0,
        },
        vision_config={"depth": 2, "hidden_size": 16, "intermediate_size": 16, "num_heads": 2, "out_hidden_size": 16},
        hidden_size=16,
        vocab_size=152064,
        vision_end_token_id=151653,
        vision_start_token_id=151652,
        vision_token_id=151654,
    )
    return {
        "transformer": transformer.eval(),
        "vae": vae.eval(),
        "text_encoder": Qwen2_5_VLForConditionalGeneration(config).eval(),
        "tokenizer": build_qwen_tokenizer(),
        "scheduler": qwen_image_scheduler(),
    }


def tiny_hunyuan_video15_components(seed: int = 0) -> dict:
    """Tiny HunyuanVideo 1.5: diffusers' fast-test ``HunyuanVideo15Transformer3DModel`` (t2v, one layer) and
    ``AutoencoderKLHunyuanVideo15`` (4 latent channels, 4x spatial and 2x temporal compression), a two-layer
    ``Qwen2_5_VLTextModel`` over the local Qwen-style tokenizer, a small T5 encoder over ``ByT5Tokenizer`` (built
    in-process: byte-level), its CFG guider and the fast test's static-shift scheduler."""
    from diffusers import (
        AutoencoderKLHunyuanVideo15,
        FlowMatchEulerDiscreteScheduler,
        HunyuanVideo15Transformer3DModel,
    )
    from diffusers.guiders import ClassifierFreeGuidance
    from transformers import ByT5Tokenizer, Qwen2_5_VLTextConfig, Qwen2_5_VLTextModel, T5Config, T5EncoderModel

    torch.manual_seed(seed)
    transformer = HunyuanVideo15Transformer3DModel(
        in_channels=9,
        out_channels=4,
        num_attention_heads=2,
        attention_head_dim=8,
        num_layers=1,
        num_refiner_layers=1,
        mlp_ratio=2.0,
        patch_size=1,
        patch_size_t=1,
        text_embed_dim=16,
        text_embed_2_dim=32,
        image_embed_dim=12,
        rope_axes_dim=(2, 2, 4),
        target_size=16,
        task_type="t2v",
    )
    torch.manual_seed(seed)
    vae = AutoencoderKLHunyuanVideo15(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        block_out_channels=(16, 16),
        layers_per_block=1,
        spatial_compression_ratio=4,
        temporal_compression_ratio=2,
        downsample_match_channel=False,
        upsample_match_channel=False,
    )
    torch.manual_seed(seed)
    qwen = Qwen2_5_VLTextConfig(
        hidden_size=16,
        intermediate_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=2,
        rope_scaling={"mrope_section": [1, 1, 2], "rope_type": "default", "type": "default"},
        rope_theta=1000000.0,
    )
    text_encoder = Qwen2_5_VLTextModel(qwen)
    torch.manual_seed(seed)
    t5 = T5Config(
        vocab_size=1103,
        d_model=32,  # the transformer's text_embed_2_dim
        d_kv=8,
        d_ff=37,
        num_layers=2,
        num_heads=4,
        relative_attention_num_buckets=8,
        decoder_start_token_id=0,
        pad_token_id=0,
        eos_token_id=1,
    )
    return {
        "transformer": transformer.eval(),
        "vae": vae.eval(),
        "scheduler": FlowMatchEulerDiscreteScheduler(shift=7.0),
        "text_encoder": text_encoder.eval(),
        "text_encoder_2": T5EncoderModel(t5).eval(),
        "tokenizer": build_qwen_tokenizer(),
        "tokenizer_2": ByT5Tokenizer(),
        "guider": ClassifierFreeGuidance(guidance_scale=1.0),
    }
