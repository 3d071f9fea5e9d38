"""Trains small networks of the real diffusers classes on the smooth synthetic worlds and saves them as pipelines.

    python -m cdgs_gen.synthetic.train_demo_models [--kinds panorama video] [--minutes 14] [--seed 0]
        [--out synthetic/demo_models] [--parameterisation diffusion|flow]

The closed-form demo models are the exact score of their world; a trained network is not, and that is the point:
every mechanism of the search is measured on both (``length_bench``). Each network is fitted to fresh samples of
the *smooth* world (:meth:`~cdgs_gen.synthetic.worlds.GaussianWorld.smooth`, where seams cost the most), with the
prompt side of the demo models (half the rows name their style, half do not: the multimodal case):

* panorama: a ``UNet2DConditionModel`` (blocks 16 / 32, one cross-attention block on the demo text encoder's
  style marks) on `(3, 8, 16)` latent windows, epsilon prediction on Stable Diffusion's noise schedule;
* video: a ``CogVideoXTransformer3DModel`` (2 layers, 2 heads of 16) on `(4, 3, 8, 8)` latent clips,
  v-prediction on CogVideoX-2B's schedule (zero terminal SNR, SNR shift 3).

Training: AdamW, cosine decay, fixed seed, a fixed wall-clock budget per model (``--minutes``; 2 CPU cores), an EMA
of the weights (the saved ones). Each model's own quality is printed and written beside it (``quality.json``):
the fraction of its lone windows in distribution under the world's 0.9999 quantile, and its epsilon error against
the exact score by noise level. Load with ``load_demo_panorama(world="smooth", trained=True)``.

``--parameterisation flow`` trains the same networks as flow-matching models instead: flow samples
``x_s = (1 - s) x0 + s eps`` at levels drawn as the sampler visits them (uniform, then SD3's / Wan's shift 3), the
velocity ``eps - x0`` as the target, timestep ``s * 1000``; they ship with ``FlowMatchEulerDiscreteScheduler``
(shift 3) in ``<kind>_smooth_flow_trained`` and load with ``load_demo_panorama(world="smooth", trained=True,
schedule="flow")``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import time
from pathlib import Path

import torch

from cdgs_gen.synthetic.fit_demo_models import (
    DEFAULT_OUT,
    PANORAMA_WINDOW,
    VIDEO_WINDOW_FRAMES,
    build_panorama_pipeline,
    build_video_pipeline,
)
from cdgs_gen.synthetic.worlds import PanoramaWorld, VideoWorld, nll_threshold

TRAINED_FOLDER = {"panorama": "panorama_smooth_trained", "video": "video_smooth_trained"}
PARAMETERISATIONS = ("diffusion", "flow")


def trained_folder(kind: str, parameterisation: str = "diffusion") -> str:
    return TRAINED_FOLDER[kind] if parameterisation == "diffusion" else f"{kind}_smooth_flow_trained"


def _flow_levels(size: int, generator) -> torch.Tensor:
    """Flow levels as the sampler visits them: uniform, then the static shift (more time at high noise)."""
    from cdgs_gen.synthetic import FLOW_SHIFT

    u = torch.rand(size, generator=generator)
    return FLOW_SHIFT * u / (1 + (FLOW_SHIFT - 1) * u)


GENERIC_PROMPT = {"panorama": "a wide landscape panorama", "video": "a subject moving"}
STYLED_PROMPT = {"panorama": "a {} landscape panorama", "video": "a {} subject moving"}
TEXT_LENGTH = 32


def panorama_unet():
    from diffusers import UNet2DConditionModel

    return UNet2DConditionModel(
        sample_size=PANORAMA_WINDOW,
        in_channels=3,
        out_channels=3,
        block_out_channels=(16, 32),
        layers_per_block=1,
        down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
        up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
        cross_attention_dim=4,
        attention_head_dim=8,
        norm_num_groups=8,
    )


def video_transformer():
    from diffusers import CogVideoXTransformer3DModel

    return CogVideoXTransformer3DModel(
        num_attention_heads=2,
        attention_head_dim=16,
        in_channels=3,
        out_channels=3,
        time_embed_dim=16,
        text_embed_dim=4,
        num_layers=2,
        sample_width=8,
        sample_height=8,
        sample_frames=4 * (VIDEO_WINDOW_FRAMES - 1) + 1,
        patch_size=2,
        temporal_compression_ratio=4,
        max_text_seq_length=TEXT_LENGTH,
        use_rotary_positional_embeddings=False,
        use_learned_positional_embeddings=False,
    )


def _prompt_embeddings(kind: str, pipe, names: list[str]) -> torch.Tensor:
    """`(1 + K, L, D)`: the generic prompt's embedding, then each style's, exactly as the pipeline encodes them."""
    prompts = [GENERIC_PROMPT[kind]] + [STYLED_PROMPT[kind].format(n) for n in names]
    with torch.no_grad():
        if kind == "panorama":
            return torch.cat([pipe.encode_prompt(p, "cpu", 1, False)[0] for p in prompts])
        embeds = [
            pipe.encode_prompt(p, do_classifier_free_guidance=False, max_sequence_length=TEXT_LENGTH)[0]
            for p in prompts
        ]
        return torch.cat(embeds)


def _world(kind: str):
    return (PanoramaWorld() if kind == "panorama" else VideoWorld()).smooth()


def _batch(kind: str, world, names, embeds, size: int, generator):
    """Fresh samples of the world (any crop of a scene is a window), half of them with their style's prompt."""
    style = torch.randint(0, len(names), (size,), generator=generator)
    named = torch.rand(size, generator=generator) < 0.5
    rows = []
    for k, name in enumerate(names):
        count = int((style == k).sum())
        if count:
            length = PANORAMA_WINDOW if kind == "panorama" else VIDEO_WINDOW_FRAMES
            rows.append(world.sample(name, length, count, generator).float())
    x0 = torch.cat(rows)
    order = torch.cat([torch.nonzero(style == k).flatten() for k in range(len(names))])
    x0 = x0[torch.argsort(order)]  # back to the rows' order
    cond = embeds[torch.where(named, style + 1, torch.zeros_like(style))]
    return x0, cond


def _forward(kind: str, model, noisy, t, cond):
    if kind == "panorama":
        return model(noisy, t, encoder_hidden_states=cond).sample
    return model(hidden_states=noisy, encoder_hidden_states=cond, timestep=t).sample


def train(
    kind: str,
    minutes: float,
    seed: int = 0,
    batch_size: int = 64,
    lr: float = 1e-3,
    log=print,
    parameterisation: str = "diffusion",
):
    """Trains one model for ``minutes`` of wall time; returns the pipeline with the EMA weights in place."""
    from cdgs_gen.synthetic import as_flow_matching

    torch.manual_seed(seed)
    world = _world(kind)
    names = world.style_names()
    build = build_panorama_pipeline if kind == "panorama" else build_video_pipeline
    pipe = build(world=world, exact=True)  # tokenizer, text encoder, VAE and scheduler of the smooth demo world
    flow = parameterisation == "flow"
    if flow:
        pipe = as_flow_matching(pipe)  # its scheduler: FlowMatchEuler, shift 3
    embeds = _prompt_embeddings(kind, pipe, names)
    model = panorama_unet() if kind == "panorama" else video_transformer()
    ema = copy.deepcopy(model).requires_grad_(False)
    abar_table = None if flow else pipe.scheduler.alphas_cumprod.float()
    v_prediction = kind == "video"
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    generator = torch.Generator().manual_seed(seed)
    budget = minutes * 60
    start = time.perf_counter()
    step, running = 0, None
    while (elapsed := time.perf_counter() - start) < budget:
        for group in optimiser.param_groups:  # cosine decay over the wall-clock budget
            group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * min(elapsed / budget, 1.0)))
        x0, cond = _batch(kind, world, names, embeds, batch_size, generator)
        eps = torch.randn(x0.shape, generator=generator)
        if flow:
            s = _flow_levels(batch_size, generator)
            t = s * 1000
            s = s.reshape(-1, *([1] * (x0.ndim - 1)))
            noisy, target = (1 - s) * x0 + s * eps, eps - x0
        else:
            t = torch.randint(0, len(abar_table), (batch_size,), generator=generator)
            a = abar_table[t].reshape(-1, *([1] * (x0.ndim - 1)))
            noisy = a.sqrt() * x0 + (1 - a).sqrt() * eps
            target = a.sqrt() * eps - (1 - a).sqrt() * x0 if v_prediction else eps
        loss = torch.nn.functional.mse_loss(_forward(kind, model, noisy, t, cond), target)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimiser.step()
        with torch.no_grad():
            decay = min(0.999, (1 + step) / (10 + step))
            for e, p in zip(ema.parameters(), model.parameters()):
                e.lerp_(p, 1 - decay)
        running = loss.item() if running is None else 0.98 * running + 0.02 * loss.item()
        step += 1
        if step % 500 == 0:
            log(f"{kind}: step {step}, {elapsed / 60:.1f} min, loss {running:.5f}")
    log(f"{kind}: {step} steps in {(time.perf_counter() - start) / 60:.1f} min, final loss {running:.5f}")
    components = dict(pipe.components)
    components["unet" if kind == "panorama" else "transformer"] = ema.eval()
    trained = type(pipe)(**components)
    trained.set_progress_bar_config(disable=True)
    info = {"steps": step, "minutes": minutes, "batch_size": batch_size, "final_loss": running}
    return trained, {**info, "parameterisation": parameterisation}


def quality(kind: str, pipe, lone: int = 64, seed: int = 0) -> dict:
    """The trained model's own quality: its lone windows (one window, the benchmark's sampler) in distribution under
    the world's 0.9999 quantile, and its epsilon error against the exact score of the world by noise level."""
    from cdgs_gen import CDGSConfig

    world = _world(kind)
    window = PANORAMA_WINDOW if kind == "panorama" else VIDEO_WINDOW_FRAMES
    steps = 50 if kind == "panorama" else 30
    size = {"height": 64, "width": 8 * PANORAMA_WINDOW} if kind == "panorama" else {"num_frames": 13}
    extra = {"max_sequence_length": TEXT_LENGTH} if kind == "video" else {}
    out = pipe(
        [GENERIC_PROMPT[kind]] * lone,
        num_inference_steps=steps,
        guidance_scale=1.0,
        output_type="latent",
        generator=[torch.Generator().manual_seed(seed + s) for s in range(lone)],
        search=CDGSConfig(method="multidiffusion", num_candidates=1),
        **size,
        **extra,
    )
    samples = (out.images if kind == "panorama" else out.frames).double()
    nll = world.window_nll(samples, window).min(dim=1)
    threshold = nll_threshold(world, window)
    from cdgs_gen.synthetic import as_flow_matching

    exact = (build_panorama_pipeline if kind == "panorama" else build_video_pipeline)(world=world, exact=True)
    flow = not hasattr(pipe.scheduler, "alphas_cumprod")
    if flow:
        exact = as_flow_matching(exact)
    exact_model = exact.unet if kind == "panorama" else exact.transformer
    trained_model = pipe.unet if kind == "panorama" else pipe.transformer
    embeds = _prompt_embeddings(kind, pipe, world.style_names())
    gen = torch.Generator().manual_seed(seed + 1)
    x0, cond = _batch(kind, world, world.style_names(), embeds, 256, gen)
    errors = {}
    if flow:  # velocity error by flow level; eps = x_s + (1 - s) v and x0 = x_s - s v carry it as below
        for s in (0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.95):
            noisy = (1 - s) * x0 + s * torch.randn(x0.shape, generator=gen)
            tt = torch.full((x0.shape[0],), s * 1000)
            with torch.no_grad():
                diff = _forward(kind, trained_model, noisy, tt, cond).double()
                diff = diff - _forward(kind, exact_model, noisy, tt, cond).double()
            rms = float(diff.pow(2).mean().sqrt())
            errors[str(s)] = {"rms_eps_error": (1 - s) * rms, "rms_x0_error": s * rms}
        return _quality_report(world, nll, threshold, errors)
    abar_table = pipe.scheduler.alphas_cumprod.float()
    for t in (10, 50, 100, 250, 500, 750, 950):
        a = abar_table[t]
        eps = torch.randn(x0.shape, generator=gen)
        noisy = a.sqrt() * x0 + (1 - a).sqrt() * eps
        tt = torch.full((x0.shape[0],), t)
        with torch.no_grad():
            got = _forward(kind, trained_model, noisy, tt, cond).double()
            want = _forward(kind, exact_model, noisy, tt, cond).double()
        if kind == "video":  # v -> eps: eps = sqrt(a) v + sqrt(1 - a) x
            got = a.sqrt() * got + (1 - a).sqrt() * noisy.double()
            want = a.sqrt() * want + (1 - a).sqrt() * noisy.double()
        errors[str(t)] = {
            "abar": float(a),
            "rms_eps_error": float((got - want).pow(2).mean().sqrt()),
            "rms_x0_error": float(((got - want).pow(2).mean() * (1 - a) / a).sqrt()),
        }
    return _quality_report(world, nll, threshold, errors)


def _quality_report(world, nll, threshold: float, errors: dict) -> dict:
    styles = nll.indices.tolist()
    return {
        "lone_in_distribution": float((nll.values <= threshold).double().mean()),
        "lone_worst_minus_quantile": float(nll.values.max() - threshold),
        "lone_median_minus_quantile": float(nll.values.median() - threshold),
        "lone_styles": {name: styles.count(k) for k, name in enumerate(world.style_names())},
        "eps_error_by_timestep": errors,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kinds", nargs="+", default=["panorama", "video"], choices=["panorama", "video"])
    parser.add_argument("--minutes", type=float, default=14.0, help="wall-clock training budget per model")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 leaves a core for other work)")
    parser.add_argument("--parameterisation", default="diffusion", choices=PARAMETERISATIONS)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if not 0 < args.minutes <= 30:
        parser.error(f"--minutes must be in (0, 30], got {args.minutes}")
    for kind in args.kinds:
        pipe, info = train(kind, args.minutes, args.seed, args.batch_size, parameterisation=args.parameterisation)
        report = {"training": info, **quality(kind, pipe)}
        folder = args.out / trained_folder(kind, args.parameterisation)
        pipe.save_pretrained(folder)
        (folder / "quality.json").write_text(json.dumps(report, indent=2))
        print(json.dumps(report, indent=2))
        print(f"{kind}: wrote {folder}")


if __name__ == "__main__":
    main()
