"""Tiny Stable Diffusion components built in-process (random weights, a CLIP tokenizer from a local vocab).

For offline tests and CPU benchmarks: no hub access, no downloaded weights.
"""

import json
from pathlib import Path

import torch
from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel
from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer


def _bytes_to_unicode():
    bs = (
        list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    )
    cs = bs[:]
    n = 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return [chr(c) for c in cs]


def build_clip_tokenizer(folder: Path) -> CLIPTokenizer:
    """A character-level CLIP BPE tokenizer (no merges) written to ``folder``: no hub access."""
    folder.mkdir(parents=True, exist_ok=True)
    chars = _bytes_to_unicode()
    vocab = {}
    for c in chars:
        vocab.setdefault(c, len(vocab))
    for c in chars:
        vocab.setdefault(c + "</w>", len(vocab))
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    (folder / "vocab.json").write_text(json.dumps(vocab))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    return CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=16)


def sd_ddim_scheduler(set_alpha_to_one: bool = False):
    """Stable Diffusion's noise schedule (scaled linear 0.00085..0.012, offset 1) on DDIM, as the pipelines build it
    from the PNDM that SD checkpoints ship. ``set_alpha_to_one=True`` ends at the clean level (the last step returns
    the model's x0 estimate) instead of at abar = 0.99915, whose noise (std 0.029) would drown a smooth world's
    noise floor."""
    return DDIMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=set_alpha_to_one,
        steps_offset=1,
    )


def _tiny_vae(**overrides):
    """The tiny SD / SDXL VAE: four 8-channel blocks, 4 latent channels, factor 8 (``overrides``: other config
    values)."""
    return AutoencoderKL(
        block_out_channels=(8, 8, 8, 8),
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        norm_num_groups=4,
        down_block_types=("DownEncoderBlock2D",) * 4,
        up_block_types=("UpDecoderBlock2D",) * 4,
        sample_size=32,
        **overrides,
    )


def _tiny_clip_config(tokenizer, **overrides):
    """A two-layer, 16-wide CLIP text config over ``tokenizer``'s vocabulary (its last two ids as bos / eos)."""
    return CLIPTextConfig(
        bos_token_id=len(tokenizer) - 2,
        eos_token_id=len(tokenizer) - 1,
        pad_token_id=len(tokenizer) - 1,
        hidden_size=16,
        intermediate_size=32,
        num_attention_heads=2,
        num_hidden_layers=2,
        vocab_size=len(tokenizer),
        max_position_embeddings=16,
        projection_dim=16,
        **overrides,
    )


def tiny_sd_components(folder: Path, seed: int = 0) -> dict:
    tokenizer = build_clip_tokenizer(folder / "tokenizer")
    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        block_out_channels=(8, 16),
        layers_per_block=1,
        sample_size=16,
        in_channels=4,
        out_channels=4,
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=16,
        attention_head_dim=2,
        norm_num_groups=4,
    )
    vae = _tiny_vae()
    text_encoder = CLIPTextModel(_tiny_clip_config(tokenizer))
    scheduler = sd_ddim_scheduler()
    return {
        "unet": unet.eval(),
        "vae": vae.eval(),
        "text_encoder": text_encoder.eval(),
        "tokenizer": tokenizer,
        "scheduler": scheduler,
        "safety_checker": None,
        "feature_extractor": None,
        "image_encoder": None,
        "requires_safety_checker": False,
    }


def tiny_sdxl_components(folder: Path, seed: int = 0) -> dict:
    """Tiny SDXL: two CLIP text encoders (the second with projection), text-time added conditioning."""
    from transformers import CLIPTextModelWithProjection

    tokenizer = build_clip_tokenizer(folder / "tokenizer")
    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        block_out_channels=(8, 16),
        layers_per_block=1,
        sample_size=16,
        in_channels=4,
        out_channels=4,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        attention_head_dim=2,
        use_linear_projection=True,
        addition_embed_type="text_time",
        addition_time_embed_dim=4,
        projection_class_embeddings_input_dim=6 * 4 + 16,
        cross_attention_dim=32,
        norm_num_groups=4,
    )
    vae = _tiny_vae()
    config = _tiny_clip_config(tokenizer, hidden_act="gelu")
    scheduler = sd_ddim_scheduler()  # SDXL ships the same schedule (leading spacing, DDIM's default)
    return {
        "unet": unet.eval(),
        "vae": vae.eval(),
        "text_encoder": CLIPTextModel(config).eval(),
        "text_encoder_2": CLIPTextModelWithProjection(config).eval(),
        "tokenizer": tokenizer,
        "tokenizer_2": tokenizer,
        "scheduler": scheduler,
        "image_encoder": None,
        "feature_extractor": None,
        "force_zeros_for_empty_prompt": True,
    }


def build_t5_tokenizer(max_length: int = 16):
    """A small Unigram T5 tokenizer built in-process (letters, digits, punctuation): no hub, no sentencepiece file."""
    import string

    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import T5TokenizerFast

    pieces = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)]
    pieces += [("▁" + c, -1.0) for c in string.ascii_lowercase]
    pieces += [(c, -2.0) for c in string.ascii_lowercase + string.digits + string.punctuation] + [("▁", -3.0)]
    tok = Tokenizer(models.Unigram(pieces, unk_id=2))
    tok.pre_tokenizer = pre_tokenizers.Metaspace()
    tok.decoder = decoders.Metaspace()
    return T5TokenizerFast(
        tokenizer_object=tok,
        eos_token="</s>",
        unk_token="<unk>",
        pad_token="<pad>",
        extra_ids=0,
        model_max_length=max_length,
    )


def cogvideox_2b_scheduler():
    """CogVideoX-2B's shipped scheduler (CogVideoXDDIM: v-prediction, zero terminal SNR, SNR shift 3, trailing)."""
    from diffusers import CogVideoXDDIMScheduler

    return CogVideoXDDIMScheduler(
        prediction_type="v_prediction",
        timestep_spacing="trailing",
        rescale_betas_zero_snr=True,
        snr_shift_scale=3.0,
        clip_sample=False,
        set_alpha_to_one=True,
        beta_schedule="scaled_linear",
        beta_start=0.00085,
        beta_end=0.012,
    )


def tiny_cogvideox_components(seed: int = 0, style: str = "2b", num_layers: int = 1) -> dict:
    """Tiny CogVideoX: ``style="2b"`` (3-D sin-cos positions), ``"5b"`` (rotary) or ``"1.5"`` (rotary, patch_size_t=2).
    ``num_layers`` transformer blocks (diffusers' first-block cache needs two at least).

    The native clip is ``sample_frames=9`` pixel frames = 3 latent frames (4 with patch_size_t=2 padding).
    """
    from diffusers import AutoencoderKLCogVideoX, CogVideoXTransformer3DModel

    if style not in ("2b", "5b", "1.5"):
        raise ValueError(f"`style` must be '2b', '5b' or '1.5', got {style!r}.")
    torch.manual_seed(seed)
    rotary = style != "2b"
    transformer = CogVideoXTransformer3DModel(
        num_attention_heads=2,
        attention_head_dim=16,
        in_channels=4,
        out_channels=4,
        time_embed_dim=4,
        text_embed_dim=16,
        num_layers=num_layers,
        sample_width=8,
        sample_height=8,
        sample_frames=9 if style != "1.5" else 13,
        patch_size=2,
        patch_size_t=2 if style == "1.5" else None,
        temporal_compression_ratio=4,
        max_text_seq_length=16,
        use_rotary_positional_embeddings=rotary,
        use_learned_positional_embeddings=False,
        patch_bias=style != "1.5",
    )
    vae = AutoencoderKLCogVideoX(
        in_channels=3,
        out_channels=3,
        down_block_types=("CogVideoXDownBlock3D",) * 4,
        up_block_types=("CogVideoXUpBlock3D",) * 4,
        block_out_channels=(8, 8, 8, 8),
        latent_channels=4,
        layers_per_block=1,
        norm_num_groups=2,
        temporal_compression_ratio=4,
    )
    text_encoder = _tiny_t5_encoder(16)
    scheduler = cogvideox_2b_scheduler()
    return {
        "transformer": transformer.eval(),
        "vae": vae.eval(),
        "text_encoder": text_encoder.eval(),
        "tokenizer": build_t5_tokenizer(),
        "scheduler": scheduler,
    }


def _tiny_t5_encoder(d_model: int = 16):
    from transformers import T5Config, T5EncoderModel

    return T5EncoderModel(
        T5Config(
            vocab_size=128,
            d_model=d_model,
            d_kv=8,
            d_ff=32,
            num_layers=1,
            num_heads=2,
            relative_attention_num_buckets=8,
            decoder_start_token_id=0,
            pad_token_id=0,
            eos_token_id=1,
        )
    ).eval()


def _tiny_flow_vae():
    """A tiny FLUX / SD3-style VAE: the tiny VAE without quant convs, with FLUX.1's shift and scaling factors."""
    flux = dict(use_quant_conv=False, use_post_quant_conv=False, shift_factor=0.1159, scaling_factor=0.3611)
    return _tiny_vae(**flux).eval()


def tiny_flux_components(folder: Path, seed: int = 0, guidance_embeds: bool = True) -> dict:
    """Tiny FLUX.1: a one-double-block, one-single-block ``FluxTransformer2DModel`` on 4 latent channels (16 per
    packed 2 x 2 token), a CLIP text model (pooled projections) and a T5 encoder, tokenizers built locally, FLUX.1's
    ``FlowMatchEulerDiscreteScheduler`` (dynamic shift). ``guidance_embeds``: dev (True) or schnell (False)."""
    from diffusers import FlowMatchEulerDiscreteScheduler, FluxTransformer2DModel

    tokenizer = build_clip_tokenizer(folder / "tokenizer")
    torch.manual_seed(seed)
    transformer = FluxTransformer2DModel(
        patch_size=1,
        in_channels=16,
        num_layers=1,
        num_single_layers=1,
        attention_head_dim=16,
        num_attention_heads=2,
        joint_attention_dim=16,
        pooled_projection_dim=16,
        guidance_embeds=guidance_embeds,
        axes_dims_rope=(4, 4, 8),
    )
    scheduler = FlowMatchEulerDiscreteScheduler(
        shift=3.0,
        use_dynamic_shifting=True,
        base_shift=0.5,
        max_shift=1.15,
        base_image_seq_len=256,
        max_image_seq_len=4096,
    )
    return {
        "transformer": transformer.eval(),
        "vae": _tiny_flow_vae(),
        "text_encoder": CLIPTextModel(_tiny_clip_config(tokenizer)).eval(),
        "tokenizer": tokenizer,
        "text_encoder_2": _tiny_t5_encoder(16),
        "tokenizer_2": build_t5_tokenizer(16),
        "scheduler": scheduler,
        "image_encoder": None,
        "feature_extractor": None,
    }


def tiny_sd3_components(folder: Path, seed: int = 0) -> dict:
    """Tiny SD3: a one-layer ``SD3Transformer2DModel`` (patch size 2, 4 latent channels), two CLIP text models with
    projection (pooled 16 + 16) and a T5 encoder, tokenizers built locally, SD3's static-shift
    ``FlowMatchEulerDiscreteScheduler`` (shift 3)."""
    from diffusers import FlowMatchEulerDiscreteScheduler, SD3Transformer2DModel
    from transformers import CLIPTextModelWithProjection

    tokenizer = build_clip_tokenizer(folder / "tokenizer")
    torch.manual_seed(seed)
    transformer = SD3Transformer2DModel(
        sample_size=32,
        patch_size=2,
        in_channels=4,
        num_layers=1,
        attention_head_dim=8,
        num_attention_heads=2,
        caption_projection_dim=16,
        joint_attention_dim=32,
        pooled_projection_dim=32,
        out_channels=4,
        pos_embed_max_size=32,
    )
    return {
        "transformer": transformer.eval(),
        "vae": _tiny_flow_vae(),
        "text_encoder": CLIPTextModelWithProjection(_tiny_clip_config(tokenizer)).eval(),
        "tokenizer": tokenizer,
        "text_encoder_2": CLIPTextModelWithProjection(_tiny_clip_config(tokenizer)).eval(),
        "tokenizer_2": tokenizer,
        "text_encoder_3": _tiny_t5_encoder(32),
        "tokenizer_3": build_t5_tokenizer(16),
        "scheduler": FlowMatchEulerDiscreteScheduler(shift=3.0),
        "image_encoder": None,
        "feature_extractor": None,
    }


def wan_unipc_scheduler(flow_shift: float = 3.0):
    """Wan 2.1 / 2.2's shipped scheduler: UniPC on flow sigmas with a flow-velocity model (shift 3 at 480p, 5 at
    720p)."""
    from diffusers import UniPCMultistepScheduler

    return UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=flow_shift)


def tiny_wan_components(seed: int = 0, experts: int = 1, boundary_ratio: float | None = None) -> dict:
    """Tiny Wan: a two-layer ``WanTransformer3DModel`` (patch 1 x 2 x 2, 16 latent channels), the causal
    ``AutoencoderKLWan`` at its smallest (4x temporal, 8x spatial), a UMT5 encoder and a locally built T5 tokenizer,
    Wan's UniPC scheduler. ``experts=2`` adds ``transformer_2`` (Wan 2.2 A14B's low-noise expert) and
    ``boundary_ratio``."""
    from diffusers import AutoencoderKLWan, WanTransformer3DModel
    from transformers import UMT5Config, UMT5EncoderModel

    torch.manual_seed(seed)

    def transformer():
        return WanTransformer3DModel(
            patch_size=(1, 2, 2),
            num_attention_heads=2,
            attention_head_dim=12,
            in_channels=16,
            out_channels=16,
            text_dim=16,
            freq_dim=256,
            ffn_dim=32,
            num_layers=2,
            cross_attn_norm=True,
            qk_norm="rms_norm_across_heads",
            rope_max_seq_len=32,
        ).eval()

    vae = AutoencoderKLWan(
        base_dim=3, z_dim=16, dim_mult=[1, 1, 1, 1], num_res_blocks=1, temperal_downsample=[False, True, True]
    ).eval()
    text_encoder = UMT5EncoderModel(
        UMT5Config(
            vocab_size=128,
            d_model=16,
            d_kv=8,
            d_ff=32,
            num_layers=1,
            num_heads=2,
            relative_attention_num_buckets=8,
            decoder_start_token_id=0,
            pad_token_id=0,
            eos_token_id=1,
        )
    ).eval()
    config = {} if boundary_ratio is None else {"boundary_ratio": boundary_ratio}  # a config value, not a module
    return {
        "transformer": transformer(),
        "transformer_2": transformer() if experts == 2 else None,
        **config,
        "vae": vae,
        "text_encoder": text_encoder,
        "tokenizer": build_t5_tokenizer(16),
        "scheduler": wan_unipc_scheduler(),
    }


def tiny_ltx_components(seed: int = 0) -> dict:
    """Tiny LTX-Video: a one-layer ``LTXVideoTransformer3DModel`` on 8 latent channels (patch 1 x 1 x 1), the LTX VAE
    at its smallest (4x temporal, 4x spatial here; 8x / 32x in the real one), a T5 encoder and a locally built
    tokenizer, LTX's dynamic-shift ``FlowMatchEulerDiscreteScheduler``."""
    from diffusers import AutoencoderKLLTXVideo, FlowMatchEulerDiscreteScheduler, LTXVideoTransformer3DModel

    torch.manual_seed(seed)
    transformer = LTXVideoTransformer3DModel(
        in_channels=8,
        out_channels=8,
        patch_size=1,
        patch_size_t=1,
        num_attention_heads=4,
        attention_head_dim=8,
        cross_attention_dim=32,
        num_layers=1,
        caption_channels=16,
    )
    vae = AutoencoderKLLTXVideo(
        in_channels=3,
        out_channels=3,
        latent_channels=8,
        block_out_channels=(8, 8, 8, 8),
        decoder_block_out_channels=(8, 8, 8, 8),
        layers_per_block=(1, 1, 1, 1, 1),
        decoder_layers_per_block=(1, 1, 1, 1, 1),
        spatio_temporal_scaling=(True, True, False, False),
        decoder_spatio_temporal_scaling=(True, True, False, False),
        decoder_inject_noise=(False, False, False, False, False),
        upsample_residual=(False, False, False, False),
        upsample_factor=(1, 1, 1, 1),
        timestep_conditioning=False,
        patch_size=1,
        patch_size_t=1,
        encoder_causal=True,
        decoder_causal=False,
    )
    vae.use_framewise_encoding = False
    vae.use_framewise_decoding = False
    scheduler = FlowMatchEulerDiscreteScheduler(
        shift=1.0, use_dynamic_shifting=True, base_shift=0.95, max_shift=2.05, base_image_seq_len=1024,
        max_image_seq_len=4096,
    )  # fmt: skip
    return {
        "transformer": transformer.eval(),
        "vae": vae.eval(),
        "text_encoder": _tiny_t5_encoder(16),
        "tokenizer": build_t5_tokenizer(16),
        "scheduler": scheduler,
    }
