"""What the FLUX.2 panorama pipelines ([dev] and [klein]) share on top of the flow panorama body: FLUX.2's latent.

* Each token is a 2 x 2 patch of the VAE's channels (``in_channels = 4 C``), normalised by the VAE's batch-norm
  statistics. The body composes the unpatchified latent `(B, C, H / 8, W / 8)`; each window is patchified and packed
  for its model call with window-local 4D ids ``(t, h, w, l)``, so every window is a whole image to the model.
* The parents draw their noise patchified; so does this body, in the same order, then unpatchifies it.
* The shift ``mu`` is the parents' ``compute_empirical_mu`` of one window's token count and the call's step count.
* The decode undoes the batch norm, then the VAE decodes (:meth:`_vae_latents`). ``output_type="latent"`` returns
  the body's latent on [dev] (its parent's packed tokens have no panorama equivalent, as on FLUX.1) and the
  de-normalised VAE latent on [klein], as its parent does.
* The parents' first argument is ``image``, their reference images for editing: refused (see :meth:`_check_cdgs`).
"""

from __future__ import annotations

import torch
from diffusers.pipelines.flux2.pipeline_flux2 import compute_empirical_mu
from diffusers.utils.torch_utils import randn_tensor

from cdgs_gen.pipelines.flow_body import FlowPanoramaMixin


class Flux2PanoramaMixin(FlowPanoramaMixin):
    """The panorama body on FLUX.2's patchified, batch-normalised latent."""

    _latent_multiple = 2  # a token is a 2 x 2 patch of latent px
    _packed_tokens = True
    _linspace_sigmas = True
    _batch_prompts_only = "on FLUX.2: its prompt embeddings are not interpolated between windows here."

    def _schedule_mu(self, tokens: int, num_inference_steps: int) -> float:
        return compute_empirical_mu(image_seq_len=tokens, num_steps=num_inference_steps)

    def _initial_latents(self, args, population: int, dtype, device, generator) -> torch.Tensor:
        if args.latents is not None:
            return args.latents.to(device=device, dtype=dtype)
        f = 2 * self.vae_scale_factor
        shape = (population, self.transformer.config.in_channels, args.height // f, args.width // f)
        return self._unpatchify_latents(randn_tensor(shape, generator=generator, device=device, dtype=dtype))

    def _vae_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """The VAE's own latent: the batch-norm statistics undone per patchified channel."""
        patches = self._patchify_latents(latents)
        bn = self.vae.bn
        mean = bn.running_mean.view(1, -1, 1, 1).to(patches.device, patches.dtype)
        std = torch.sqrt(bn.running_var.view(1, -1, 1, 1) + self.vae.config.batch_norm_eps).to(mean)
        return self._unpatchify_latents(patches * std + mean)

    def _flux2_decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.vae.decode(self._vae_latents(z).to(self.vae.dtype), return_dict=False)[0]

    def _check_cdgs(self, cdgs) -> None:
        """FLUX.2's own refusals (reference images, a negative of other tokens than the prompt's), then the
        panorama's."""
        prompt_embeds = cdgs.prompt_embeds
        if cdgs.image is not None:
            hint = ""
            if isinstance(cdgs.image, str):
                hint = " (pass the prompt as prompt=...: the parent's first argument is `image`)"
            raise ValueError(
                "`image` (FLUX.2's reference images) is not offered on the panorama pipeline, got "
                f"{type(cdgs.image).__name__}{hint}."
            )
        negative = getattr(cdgs, "negative_prompt_embeds", None)
        if negative is not None and prompt_embeds is not None and negative.shape[1:] != prompt_embeds.shape[1:]:
            raise ValueError(
                "`negative_prompt_embeds` must have the tokens and width of `prompt_embeds` (the CFG pair runs as one "
                f"batch), got {tuple(negative.shape)} against {tuple(prompt_embeds.shape)}."
            )
        super()._check_cdgs(cdgs)

    def _flux2_model_call(self, text_ids: torch.Tensor, embeds_guidance: bool = False):
        """The window's transformer call: ``text_ids`` one prompt's `(1, L, 4)` ids (every prompt's are the same);
        ``embeds_guidance`` ([dev]): the guidance embedding gets ``guidance_scale``, read at every call so that a
        step-end callback may change it."""

        def transformer_call(model_in, t, kw):
            n = model_in.shape[0]
            patches = self._patchify_latents(model_in)
            embedded = None
            if embeds_guidance:
                embedded = torch.full((n,), float(self._guidance_scale), device=model_in.device, dtype=torch.float32)
            out = self.transformer(
                hidden_states=self._pack_latents(patches).to(self.transformer.dtype),
                timestep=torch.as_tensor(t, device=model_in.device).expand(n).to(model_in.dtype) / 1000,
                guidance=embedded,
                encoder_hidden_states=kw["prompt_embeds"],
                txt_ids=text_ids.expand(n, -1, -1),
                img_ids=self._prepare_latent_ids(patches).to(model_in.device),  # window-local positions
                joint_attention_kwargs=self._attention_kwargs,
                return_dict=False,
            )[0]
            return self._unpatchify_latents(out.transpose(1, 2).reshape(patches.shape).to(model_in.dtype))

        return transformer_call
