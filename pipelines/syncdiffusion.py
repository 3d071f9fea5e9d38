"""SyncDiffusion (Lee et al. 2023), the perceptual-guidance baseline of the panorama pipelines (``method=
"syncdiffusion"``): multidiffusion plus a pre-step latent update from an LPIPS gradient. Absolute imports only."""

from __future__ import annotations

from collections.abc import Callable

import torch

from cdgs_gen import ResamplingScheduler, WindowCompositor


def default_lpips():
    """LPIPS-VGG with its published weights (the linear heads ship with ``lpips``; VGG-16 comes from torchvision)."""
    import lpips

    try:
        return lpips.LPIPS(net="vgg", verbose=False)
    except Exception as error:  # offline: torchvision cannot fetch the VGG-16 backbone
        raise RuntimeError(
            "SyncDiffusion needs LPIPS-VGG, whose VGG-16 backbone torchvision could not load "
            f"({type(error).__name__}: {error}). Put vgg16-397923af.pth (https://download.pytorch.org/models/"
            "vgg16-397923af.pth) in $TORCH_HOME/hub/checkpoints (default ~/.cache/torch/hub/checkpoints), or pass "
            "`sync_lpips=<an LPIPS module>`."
        ) from error


def syncdiffusion_guidance(pipe, args, predict, compositor: WindowCompositor, decode: Callable):
    """The pipeline call's SyncDiffusion hook: ``args.sync_lpips`` (a module, a zero-argument factory, or None for
    LPIPS-VGG), ``args.sync_weight`` / ``sync_decay`` / ``sync_steps``."""
    lpips_net = args.sync_lpips
    if lpips_net is None:
        lpips_net = default_lpips()
    elif not isinstance(lpips_net, torch.nn.Module):
        lpips_net = lpips_net()  # a zero-argument factory
    return sync_guidance(
        predict,
        compositor,
        ResamplingScheduler(pipe.scheduler),
        decode,
        lpips_net.to(pipe._execution_device),
        args.sync_weight,
        args.sync_decay,
        args.sync_steps,
    )


def sync_guidance(
    predict,
    compositor: WindowCompositor,
    resampler: ResamplingScheduler,
    decode: Callable,
    lpips_net,
    weight: float,
    decay: float,
    sync_steps: int,
):
    """SyncDiffusion as a pre-step latent update for the first ``sync_steps`` steps.

    Each window's Tweedie x0 is decoded; LPIPS to the decoded x0 of its candidate's anchor (middle) window is
    back-propagated through the VAE decoder and the UNet to the window; the windows' gradients are merged by the
    compositor's weighted average (= averaging per-view updated latents, as SyncDiffusion does) and the latent moves
    by ``-weight * decay**i`` times that. The composition step then follows as usual.
    """
    lpips_net = lpips_net.eval()
    for p in lpips_net.parameters():
        p.requires_grad_(False)

    def guidance(i: int, t: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        if i >= sync_steps or weight == 0:
            return latents
        batch = latents.shape[0]
        model_in = resampler.model_input(latents, i).detach()
        windows = compositor.split(model_in)
        rows = compositor.rows(batch, latents.device)
        abar = resampler.abar(i)
        anchor_rows = torch.arange(batch, device=latents.device) * compositor.num_windows + compositor.num_windows // 2
        anchor_rows_sel = rows.select(anchor_rows)
        with torch.no_grad():
            anchor_out = predict(windows[anchor_rows], t, anchor_rows_sel)
            anchor_img = decode(resampler.predict_x0(anchor_out, windows[anchor_rows], abar))
        n = windows.shape[0]
        chunk = n if compositor.max_batch is None else compositor.max_batch
        grads = []
        with torch.enable_grad():
            for s in range(0, n, chunk):
                view = windows[s : s + chunk].detach().requires_grad_(True)
                sel = rows.select(slice(s, s + chunk))
                image = decode(resampler.predict_x0(predict(view, t, sel), view, abar))
                reference = anchor_img[sel.sample_index]
                loss = lpips_net(image.float(), reference.float()).sum()
                grads.append(torch.autograd.grad(loss, view)[0])
        compositor.stats.add(n + batch, -(-n // chunk) + 1, "sync")
        update = compositor.merge(torch.cat(grads), batch)
        return (latents - weight * decay**i * update).to(latents.dtype)

    return guidance
