"""CDGSPanoramaPipeline: coherent wide panoramas from Stable Diffusion 1.x / 2.x by guided compositional search.

Subclasses the living ``StableDiffusionPipeline`` and inherits its prompt encoding, latent preparation, VAE,
safety checker, LoRA / textual-inversion loaders, CPU offload and VAE slicing / tiling; only ``__call__`` is
overridden (``check_inputs`` is the body's: the parent's checks, then the CDGS ones). The panorama body shared with
the SDXL sibling is :class:`~cdgs_gen.pipelines.panorama_body.CDGSPanoramaMixin`, and the denoising is the
domain-agnostic core (:func:`cdgs_gen.guided_search`). Absolute imports only, so the file also loads as a diffusers
``custom_pipeline``.
"""

from __future__ import annotations

from typing import Any

import torch
from diffusers import StableDiffusionPipeline

from cdgs_gen import CDGSConfig, SearchGroup
from cdgs_gen.pipelines.conditioning import RowConditioning
from cdgs_gen.pipelines.panorama_body import SYNC_DEFAULTS, CDGSPanoramaMixin, CDGSPanoramaPipelineOutput

__all__ = ["CDGSPanoramaPipeline", "CDGSPanoramaPipelineOutput"]


class CDGSPanoramaPipeline(CDGSPanoramaMixin, StableDiffusionPipeline):
    r"""Panoramas of any width from a Stable Diffusion checkpoint, by Compositional Diffusion with Guided Search.

    Example:
        ```py
        >>> model = "stabilityai/stable-diffusion-2-base"
        >>> pipe = CDGSPanoramaPipeline.from_pretrained(model, torch_dtype=torch.float16).to("cuda")
        >>> out = pipe("a photo of a mountain range at twilight", height=512, width=4608, method="cdgs")
        >>> out.images[0].save("pano.png")
        ```
    """

    @torch.no_grad()
    def __call__(
        self,
        prompt: str | list[str] | None = None,
        height: int | None = None,
        width: int | None = None,
        num_inference_steps: int = 50,
        guidance_scale: float = 7.5,
        negative_prompt: str | list[str] | None = None,
        num_images_per_prompt: int = 1,
        eta: float | None = None,
        generator: torch.Generator | list[torch.Generator] | None = None,
        latents: torch.Tensor | None = None,
        prompt_embeds: torch.Tensor | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        output_type: str = "pil",
        return_dict: bool = True,
        cross_attention_kwargs: dict[str, Any] | None = None,
        guidance_rescale: float = 0.0,
        clip_skip: int | None = None,
        callback_on_step_end=None,
        callback_on_step_end_tensor_inputs: list[str] | None = None,
        window_size: int | None = None,
        stride: int | None = None,
        circular_padding: bool = False,
        method: str | None = None,
        num_candidates: int | None = None,
        elite_fraction: float | None = None,
        max_resample: int | None = None,
        exploration_end: float | None = None,
        pruning_end: float | None = None,
        inversion_fraction: float | None = None,
        max_batch_windows: int | None = None,
        return_history: bool | None = None,
        prompt_layout: str = "batch",
        decode_mode: str = "auto",
        sync_weight: float = SYNC_DEFAULTS["sync_weight"],
        sync_decay: float = SYNC_DEFAULTS["sync_decay"],
        sync_steps: int = SYNC_DEFAULTS["sync_steps"],
        sync_lpips: torch.nn.Module | None = None,
        ip_adapter_image=None,
        ip_adapter_image_embeds=None,
        search: CDGSConfig | None = None,
        inversion_guidance_scale: float | str | None = None,
        image=None,
        image_position: int | str | list | None = None,
        anchor_blend: int = 0,
        parallel: str | SearchGroup | None = None,
        callback_on_estimate=None,
        callback_on_prune=None,
    ):
        r"""Generates panoramas.

        Args:
            prompt, height, width, num_inference_steps, guidance_scale, negative_prompt, generator,
            prompt_embeds, negative_prompt_embeds, output_type, return_dict, cross_attention_kwargs,
            guidance_rescale, clip_skip, callback_on_step_end, callback_on_step_end_tensor_inputs:
                as in ``StableDiffusionPipeline``; ``height`` / ``width`` default to the parent's (the UNet's sample
                size: one window, 512 x 512 on SD 2 base); a panorama is asked for by its ``width``, any multiple
                of the VAE scale factor at least one window wide. ``generator`` is one generator, one per
                output image (batch x num_images_per_prompt) or one per candidate (batch x num_candidates).
            num_images_per_prompt: how many of the population to return per prompt, best first (<= num_candidates).
            eta, return_history: flat knobs like the ones below (None keeps ``search``'s value, else 0.0 / False);
                ``eta > 0`` needs a scheduler whose step takes it (DDIM).
            latents: `(batch * num_candidates, 4, H / 8, W / 8)` initial noise.
            window_size: window side in latent px (default: the UNet's sample size, 64 for SD 2 base).
            stride: latent px between windows (default window / 2: two-fold overlap, the paper's composition, 17
                windows at 512x4608; MultiDiffusion's stride 8 gives 65 windows, about 4x the UNet evaluations).
            circular_padding: 360-degree panorama: windows wrap around the width and the decode wraps the seam.
            method: ``"cdgs"`` (default), ``"multidiffusion"``, ``"resample"``, ``"spotdiffusion"``, ``"sequential"``
                or ``"syncdiffusion"``; default ``search.method`` when ``search`` is given.
            num_candidates: population size B per prompt (default: the cdgs preset's for cdgs, num_images_per_prompt
                otherwise).
            elite_fraction, max_resample, exploration_end, pruning_end, inversion_fraction: flat CDGS knobs; None
                keeps ``search``'s value (or ``CDGSConfig.panorama()``'s). ``CDGSConfig.paper_panorama()`` is the
                paper's setting.
            max_batch_windows: most windows per UNet call (each window is a CFG pair); None = all, halving on OOM.
            return_history: keep the per-step search records in the output.
            prompt_layout: ``"batch"`` (a list of prompts is a batch, as in diffusers) or ``"width"`` (a list of
                prompts placed left to right along one panorama; each window uses the embedding at its centre,
                interpolated between neighbouring prompts).
            decode_mode: ``"auto"`` (VAE tiled decoding when wider than two windows and the VAE has it), ``"full"``
                or ``"tiled"`` (refused for a VAE without tiled decoding).
            sync_weight, sync_decay, sync_steps: SyncDiffusion's w0, decay and number of synced steps
                (README-recommended 20, 0.95, 10; SyncDiffusion also recommends stride 16).
            sync_lpips: the LPIPS network SyncDiffusion uses (a module or a zero-argument factory); default
                LPIPS-VGG with published weights.
            search: a :class:`~cdgs_gen.CDGSConfig` with every search setting (selection, scores, composition,
                global view, ...); the flat knobs above, when set, override its fields.
            inversion_guidance_scale: the guidance scale the curvature scores (prunes, final ranking) are measured at:
                None (default) the call's ``guidance_scale`` for the whole call, a number, or ``"sampling"`` (whatever
                scale the sampler has at that moment, e.g. after a CFG-cutoff callback).
            image: an image (or a list) to keep in the panorama and generate around: PIL, an `(H, W, 3)` array or a
                `(3, H, W)` tensor in [0, 1] (uint8 arrays in 0..255), each side a multiple of the VAE scale factor, at
                most the panorama's size. Its VAE latents are held fixed (with matched noise at every level) while
                everything else is composed, resampled and searched; with ``circular_padding`` that is a 360-degree
                panorama around it. An image lower than the panorama is centred vertically.
            image_position: the left edge of each image in px (a multiple of the VAE scale factor), or ``"left"``,
                ``"center"``, ``"right"``; one per image (default ``"left"`` for one image). Images must not overlap.
            anchor_blend: px of each image, along every border it shares with generated content, that are re-rendered
                with it (a multiple of the VAE scale factor): held for a ramp of the levels (deeper, longer) and
                then generated, so the border is blended instead of fixed. 0 (default): every image pixel is held.
            parallel: spread this one generation over the processes of a torch.distributed group (``accelerate
                launch`` / ``torchrun``; every process makes the same call with the same seeds): ``"candidates"``
                deals the population to the processes, ``"windows"`` splits every model call's windows (for fewer
                candidates than processes); a :class:`cdgs_gen.SearchGroup` names another group. The result is
                decoded on process 0 only; on the others ``images`` is None. Not with ``method="syncdiffusion"``.
            callback_on_estimate: ``callback_on_estimate(pipe, i, x0)`` after the model is asked at each step
                ``i``, with every candidate's Tweedie estimate of the clean latents `x0` (batch x num_candidates
                first; in the sequential composition after each window, the finished part, ``i`` = windows done):
                previews of the search at no extra model call (the app decodes them).
            callback_on_prune: ``callback_on_prune(pipe, record)`` after each prune, with its
                :class:`~cdgs_gen.StepRecord` (every candidate's score, the survivors), while the search runs.
            ip_adapter_image, ip_adapter_image_embeds: not supported (a ``ValueError``, as is a loaded IP-Adapter).

        Returns:
            :class:`CDGSPanoramaPipelineOutput`, or ``(images, nsfw_content_detected)`` when ``return_dict=False``
            (as the parent; the scores stay on the output object).
        """
        args, config = self._begin_call(locals())
        batch_size = self._start_panorama(args)
        lora_scale = cross_attention_kwargs.get("scale", None) if cross_attention_kwargs is not None else None
        # One embedding per prompt (or per placed prompt); candidates share it, rows look it up.
        cond, uncond = self.encode_prompt(
            prompt,
            self._execution_device,
            1,
            self.do_classifier_free_guidance,
            negative_prompt,
            prompt_embeds=prompt_embeds,
            negative_prompt_embeds=negative_prompt_embeds,
            lora_scale=lora_scale,
            clip_skip=self.clip_skip,
        )
        conditioning = RowConditioning(
            {"encoder_hidden_states": cond},
            {"encoder_hidden_states": uncond} if self.do_classifier_free_guidance else None,
            args.num_candidates,
            placement=self._placement(args),
        )
        scaling = self.vae.config.scaling_factor

        def unet_call(model_in, t, kw):
            return self.unet(
                model_in,
                t,
                encoder_hidden_states=kw["encoder_hidden_states"],
                cross_attention_kwargs=self.cross_attention_kwargs,
                return_dict=False,
            )[0]

        return self._generate_panorama(
            args,
            config,
            batch_size,
            conditioning,
            model_call=unet_call,
            decode=lambda z: self.vae.decode(z.to(self.vae.dtype) / scaling, return_dict=False)[0],
            latent_dtype=cond.dtype,
            callback_names={
                "prompt_embeds": "encoder_hidden_states",
                "negative_prompt_embeds": "encoder_hidden_states",
            },
        )
