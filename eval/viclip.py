"""ViCLIP (InternVid, Wang et al. 2023), the video-text model of VBench's overall consistency, written from its public
description so that the official checkpoint ``ViClip-InternVid-10M-FLT.pth`` loads into it key for key.

- Vision: CLIP ViT-L/14 at 224 px (24 layers, width 1024, 16 heads, output 768) whose patch embedding is a
  ``Conv3d`` with a temporal kernel of 1; a learned temporal position embedding (8 frames) is added to every patch
  token; the class token of the first frame and all frames' patch tokens attend jointly (space-time attention); the
  class token after ``ln_post``, times ``proj``, is the video embedding.
- Text: CLIP's causal text transformer (12 layers, width 768, 12 heads) with a 32-token context; the end-of-text
  token after ``ln_final``, times ``text_projection``, is the text embedding. Tokens come from CLIP's BPE tokenizer
  (open_clip's copy of it, the same vocabulary file).
- Both use QuickGELU and ``nn.MultiheadAttention`` (so ``attn.in_proj_weight`` / ``attn.out_proj.*`` are the keys).

Only inference is written: no masking, drop-path or checkpointing (VBench evaluates with none of them active).
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import nn


class QuickGELU(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * torch.sigmoid(1.702 * x)


class ResidualAttentionBlock(nn.Module):
    """Pre-norm transformer block with CLIP's parameter names; sequence-first input `(L, N, D)`."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(width, heads)
        self.ln_1 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            OrderedDict(
                [("c_fc", nn.Linear(width, width * 4)), ("gelu", QuickGELU()), ("c_proj", nn.Linear(width * 4, width))]
            )
        )
        self.ln_2 = nn.LayerNorm(width)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        y = self.ln_1(x)
        x = x + self.attn(y, y, y, need_weights=False, attn_mask=attn_mask)[0]
        return x + self.mlp(self.ln_2(x))


class Transformer(nn.Module):
    def __init__(self, width: int, layers: int, heads: int):
        super().__init__()
        self.resblocks = nn.ModuleList(ResidualAttentionBlock(width, heads) for _ in range(layers))

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        for block in self.resblocks:
            x = block(x, attn_mask)
        return x


class ViCLIPVision(nn.Module):
    """`(B, 3, T, H, W)` normalised pixels -> `(B, output_dim)`."""

    def __init__(
        self,
        input_resolution: int = 224,
        patch_size: int = 14,
        width: int = 1024,
        layers: int = 24,
        heads: int = 16,
        output_dim: int = 768,
        num_frames: int = 8,
    ):
        super().__init__()
        self.conv1 = nn.Conv3d(3, width, (1, patch_size, patch_size), (1, patch_size, patch_size), bias=False)
        scale = width**-0.5
        self.class_embedding = nn.Parameter(scale * torch.randn(width))
        self.positional_embedding = nn.Parameter(scale * torch.randn((input_resolution // patch_size) ** 2 + 1, width))
        self.temporal_positional_embedding = nn.Parameter(torch.zeros(1, num_frames, width))
        self.ln_pre = nn.LayerNorm(width)
        self.transformer = Transformer(width, layers, heads)
        self.ln_post = nn.LayerNorm(width)
        self.proj = nn.Parameter(scale * torch.randn(width, output_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv1(x)  # (B, D, T, h, w)
        b, d, t, h, w = x.shape
        x = x.permute(0, 2, 3, 4, 1).reshape(b * t, h * w, d)
        cls = self.class_embedding.to(x.dtype).expand(b * t, 1, d)
        x = torch.cat([cls, x], dim=1) + self.positional_embedding.to(x.dtype)  # spatial positions, per frame
        cls_tokens = x[:b, :1]  # the class token (the first rows of the (b t) batch, as ViCLIP takes it)
        patches = x[:, 1:].reshape(b, t, h * w, d).transpose(1, 2)  # (B, n, T, D)
        temporal = self.temporal_positional_embedding
        patches = patches + (temporal.mean(1, keepdim=True) if t == 1 else temporal[:, :t]).unsqueeze(0)
        x = torch.cat([cls_tokens, patches.reshape(b, h * w * t, d)], dim=1)  # tokens ordered (n t), as ViCLIP's
        x = self.ln_pre(x).permute(1, 0, 2)
        x = self.ln_post(self.transformer(x))
        return x[0] @ self.proj


class ViCLIPText(nn.Module):
    """Token ids `(B, context)` -> `(B, embed_dim)`: causal attention, the end-of-text token (largest id) pooled."""

    def __init__(
        self,
        embed_dim: int = 768,
        context_length: int = 32,
        vocab_size: int = 49408,
        width: int = 768,
        heads: int = 12,
        layers: int = 12,
    ):
        super().__init__()
        self.context_length = context_length
        self.transformer = Transformer(width, layers, heads)
        self.token_embedding = nn.Embedding(vocab_size, width)
        self.positional_embedding = nn.Parameter(torch.randn(context_length, width) * 0.01)
        self.ln_final = nn.LayerNorm(width)
        self.text_projection = nn.Parameter(torch.randn(width, embed_dim) * width**-0.5)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        x = self.token_embedding(tokens) + self.positional_embedding
        n = tokens.shape[1]
        mask = torch.full((n, n), float("-inf"), device=x.device, dtype=x.dtype).triu_(1)
        x = self.ln_final(self.transformer(x.permute(1, 0, 2), mask).permute(1, 0, 2))
        return x[torch.arange(x.shape[0]), tokens.argmax(dim=-1)] @ self.text_projection


class ViCLIP(nn.Module):
    """The video-text model: ``encode_vision(frames)`` with frames `(B, T, 3, 224, 224)` (CLIP-normalised) and
    ``encode_text(list_of_str)``. ``temp`` is the contrastive temperature (kept so the official file loads strictly).
    """

    def __init__(
        self, num_frames: int = 8, context_length: int = 32, vision: dict | None = None, text: dict | None = None
    ):
        super().__init__()
        self.vision_encoder = ViCLIPVision(num_frames=num_frames, **(vision or {}))
        self.text_encoder = ViCLIPText(context_length=context_length, **(text or {}))
        self.temp = nn.Parameter(torch.tensor(1 / 100.0))
        import open_clip

        # CLIP's BPE tokenizer (bpe_simple_vocab_16e6), lower-cased and whitespace-cleaned, truncated with the
        # end-of-text token kept last: ViCLIP's own tokenize() on the same vocabulary.
        self.tokenizer = open_clip.tokenizer.SimpleTokenizer(context_length=context_length)

    def encode_vision(self, frames: torch.Tensor) -> torch.Tensor:
        return self.vision_encoder(frames.permute(0, 2, 1, 3, 4))

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        device = self.text_encoder.token_embedding.weight.device
        return self.text_encoder(self.tokenizer(list(texts)).to(device))
