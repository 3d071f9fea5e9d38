"""What the page shows, as plain functions the tests call without a browser: previews, the population strip, the
score chart and prune log, the result at a size a person can see with its windows marked, the lines that say
which candidate came back and what the run cost; and what a generation runs under to feed them (the progress bar,
the planned cost)."""

from __future__ import annotations

import math

# the page shows a result at least this high (px): the demo's 64-px panoramas are enlarged by a whole factor,
# pixel for pixel (nearest neighbour), so what is shown is what the file holds
MIN_SHOWN_HEIGHT = 256


def _preview_images(pipe, kind: str, x0, limit: int = 8) -> list:
    """Each candidate's Tweedie estimate decoded (a panorama, or a video's middle frame), as PIL images."""
    import numpy as np
    import PIL.Image
    import torch

    images = []
    with torch.no_grad():
        for z in x0[:limit]:
            z = z[None].to(pipe.vae.dtype)
            if kind == "panorama":
                pixels = pipe.vae.decode(z / pipe.vae.config.scaling_factor, return_dict=False)[0][0]
            else:
                decoded = pipe.decode_latents(z)  # (1, C, F, H, W)
                pixels = decoded[0, :, decoded.shape[2] // 2]
            array = ((pixels.float().clamp(-1, 1) + 1) * 127.5).round().byte().permute(1, 2, 0).cpu().numpy()
            images.append(PIL.Image.fromarray(np.ascontiguousarray(array)))
    return images


def prune_position(record, steps: int | None = None, sequential: bool = False) -> str:
    """Where a prune happened, in the words of the composition: after window w (the sequential loop prunes after
    windows; its history counts window-steps) or at step i of the schedule."""
    if sequential and steps:
        return f"after window {record.step // steps + 1}"
    return f"step {record.step}"


def score_chart(history: list | None, steps: int | None = None, sequential: bool = False):
    """The search over its prunes: every candidate's score relative to the best of that prune (0 = the best; lower
    is better), so the gaps between candidates show at every prune; survivors filled, the pruned hollow. The x axis
    is the window after which it pruned (sequential) or the step. None when the run did not prune."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    prunes = [r for r in (history or []) if r.pruned and r.scores]
    if not prunes:
        return None
    by_window = sequential and bool(steps)
    fig, ax = plt.subplots(figsize=(6, 3))
    for r in prunes:
        scores = r.scores[0]
        best = min(scores)
        kept = set(r.survivors or range(len(scores)))
        x = r.step // steps + 1 if by_window else r.step
        for j, score in enumerate(scores):
            ax.scatter(x, score - best, s=28, color="C0", facecolors="C0" if j in kept else "none")
    ax.set_xlabel("window (pruned after it)" if by_window else "step")
    ax.set_ylabel("score - best score (lower is better)")
    ax.set_title("filled: survived, hollow: pruned", fontsize=10)
    fig.tight_layout()
    return fig


def population_strip(images: list, vertical: bool = True, gap: int = 2):
    """The population's previews in one image: one row per candidate (panoramas) or side by side (video frames),
    on white gaps. Nothing is written on the pictures (a caption says what each tile is)."""
    import PIL.Image

    w, h = images[0].size
    n = len(images)
    size = (w, n * h + (n - 1) * gap) if vertical else (n * w + (n - 1) * gap, h)
    strip = PIL.Image.new("RGB", size, (255, 255, 255))
    for j, image in enumerate(images):
        strip.paste(image, (0, j * (h + gap)) if vertical else (j * (w + gap), 0))
    return strip


def prune_line(record, steps: int | None = None, sequential: bool = False) -> str:
    """One prune as the page's search log shows it: where (after window w, or step i), every candidate's score, the
    survivors marked."""
    scores = record.scores[0]
    where = prune_position(record, steps, sequential)
    if record.survivors is None:  # window selection: the best spliced paths' costs, best first
        return f"{where}: spliced paths " + " ".join(f"{score:.2f}" for score in scores)
    kept = set(record.survivors)
    marks = ["**" if j in kept else "~~" for j in range(len(scores))]
    parts = [f"{mark}{score:.2f}{mark}" for mark, score in zip(marks, scores)]
    return f"{where}: " + " ".join(parts) + f" ({len(kept)} survive)"


def compare_table(runs: list) -> str:
    rows = ["| method | NFE | seconds | score |", "|---|---|---|---|"]
    for run in runs:
        m = run.manifest
        score = "-" if m["scores"] is None else f"{m['scores'][0]:.3f}"
        rows.append(f"| {run.method} | {m['nfe_total']} | {m['seconds']:.2f} | {score} |")
    return "\n".join(rows)


def shown_size(image, min_height: int = MIN_SHOWN_HEIGHT):
    """``image`` enlarged by the smallest whole factor that makes it at least ``min_height`` px high (nearest
    neighbour: each pixel a k x k block); an image already that high is returned as it is."""
    import PIL.Image

    k = max(1, math.ceil(min_height / image.size[1]))
    return image if k == 1 else image.resize((image.size[0] * k, image.size[1] * k), PIL.Image.NEAREST)


def window_spans(pipe, kind: str, kwargs: dict) -> list[tuple[int, int]]:
    """The call's windows as [first, last] spans: panorama columns in px, or video frames (a latent frame j covers
    frames (j - 1) k + 1 .. j k of a causal video VAE with temporal factor k; latent 0 is frame 0)."""
    from cdgs_gen.windows import plan_windows

    call, _ = pipe.resolve_call(**kwargs)
    if kind == "panorama":
        f = pipe.vae_scale_factor
        plan = plan_windows(call.width // f, call.window_size, call.stride)
        return [(start * f, (start + call.window_size) * f - 1) for start in plan.starts]
    k = getattr(pipe, "vae_scale_factor_temporal", 4)
    latent = (call.num_frames - 1) // k + 1
    plan = plan_windows(latent, call.window_frames, call.stride)

    def first(j):
        return 0 if j == 0 else (j - 1) * k + 1

    return [(first(s), min(call.num_frames - 1, (s + call.window_frames - 1) * k)) for s in plan.starts]


def window_borders(image, spans: list[tuple[int, int]], scale: int = 1):
    """A copy of a panorama with each window's left and right edge drawn as a 1-px line (window by window in
    alternating colours, so overlapping windows stay apart). ``scale``: the image is a shown copy, ``scale`` x the
    file's size."""
    import PIL.ImageDraw

    marked = image.convert("RGB").copy()
    draw = PIL.ImageDraw.Draw(marked)
    colours = ((255, 255, 255), (255, 0, 255))
    h = marked.size[1]
    for j, (a, b) in enumerate(spans):
        for x in (a * scale, (b + 1) * scale - 1):
            draw.line([(x, 0), (x, h - 1)], fill=colours[j % 2], width=1)
    return marked


def spans_line(kind: str, spans: list[tuple[int, int]]) -> str:
    unit = "px" if kind == "panorama" else "frames"
    return f"{len(spans)} windows ({unit}): " + ", ".join(f"{a}-{b}" for a, b in spans)


def returned_line(scores: list | None, population: int, rank_by: str) -> str:
    """Which candidate the page shows, and why."""
    if scores is None or population <= 1:
        return "Returned: the only candidate (one candidate per output: nothing to rank)."
    how = {
        "inversion": "the final inversion-curvature score",
        "prunes": "the curvature of its prunes",
        "rendered": "the curvature of its windows once the pass rendered it",
    }[rank_by]
    return f"Returned: the best of the {population} final candidates by {how}, {scores[0]:.3f} (lower is better)."


def done_line(seconds: float, evaluations: int, multidiffusion: int | None) -> str:
    """The run's last line: its time and its window evaluations beside multidiffusion's on the same window plan."""
    against = (
        ""
        if not multidiffusion
        else (f", {evaluations / multidiffusion:.2f}x multidiffusion's {multidiffusion} on this window plan")
    )
    return f"Done in {seconds:.1f} s: {evaluations} window evaluations{against}."


class _Reporter:
    """A tqdm stand-in for the pipeline's progress bar that reports ``(done, total)``."""

    def __init__(self, total: int, report):
        self.total, self.done, self.report = total, 0, report

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def update(self, n: int = 1):
        self.done += n
        self.report(self.done, self.total)

    def set_description(self, *args, **kwargs):
        pass

    def set_postfix(self, *args, **kwargs):
        pass


class _reporting_progress:
    """Within it, ``pipe.progress_bar(total=...)`` reports to ``on_progress`` (the page's progress bar)."""

    def __init__(self, pipe, on_progress):
        self.pipe, self.on_progress = pipe, on_progress

    def __enter__(self):
        if self.on_progress is not None:
            self.pipe.progress_bar = lambda total=None, **kw: _Reporter(total or 1, self.on_progress)
        return self

    def __exit__(self, *exc):
        self.pipe.__dict__.pop("progress_bar", None)  # back to the pipeline's own method
        return False


class _planned_cost:
    """Within it, the pipeline's logged planned cost (:class:`cdgs_gen.cost.PlannedCost`, logged at INFO before the
    search starts) is collected into the list it yields."""

    def __enter__(self):
        import logging

        self.log, self.seen = logging.getLogger("cdgs_gen.pipelines.call"), []
        seen = self.seen

        class Collect(logging.Handler):
            def emit(self, record):
                if getattr(record, "cdgs_cost", None) is not None:
                    seen.append(record.cdgs_cost)

        self.handler, self.level = Collect(), self.log.level
        self.log.addHandler(self.handler)
        if not self.log.isEnabledFor(logging.INFO):
            self.log.setLevel(logging.INFO)
        return seen

    def __exit__(self, *exc):
        self.log.removeHandler(self.handler)
        self.log.setLevel(self.level)
        return False
