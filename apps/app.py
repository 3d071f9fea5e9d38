"""``cdgs-gen app``: a Gradio page to generate panoramas and long videos, watch the search, compare methods.

    cdgs-gen app                                   # the bundled demo models, offline, on http://127.0.0.1:7860
    cdgs-gen app --model stabilityai/stable-diffusion-2-base --video-model zai-org/CogVideoX-2b --device cuda
    python -m cdgs_gen.apps.app ...                      # the same

Gradio is an optional extra (``pip install "cdgs-gen[app]"``). The page's work is done by plain functions
(:func:`generate`, :func:`compare`, :func:`score_chart`) that the tests call without a browser; the page only wires
them to inputs. One request runs at a time; the others wait in Gradio's queue. Bad input (a size, a knob) comes
back as the pipeline's own message on the page (``gr.Error``), never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .page_parts import (  # noqa: F401  (re-exported: the page's pictures and lines)
    _planned_cost,
    _preview_images,
    _reporting_progress,
    compare_table,
    done_line,
    population_strip,
    prune_line,
    prune_position,
    returned_line,
    score_chart,
    shown_size,
    spans_line,
    window_borders,
    window_spans,
)

INSTALL_HINT = 'the app needs Gradio, an optional extra: pip install "cdgs-gen[app]"'
KINDS = ("panorama", "video")


@dataclass
class Models:
    """Where the app's pipelines come from (None: the bundled demo model), loaded once, on first use."""

    panorama: str | None = None
    video: str | None = None
    device: str = "cpu"
    dtype: str = "float32"
    _pipes: dict = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def pipe(self, kind: str):
        from cdgs_gen.apps.cli.loading import load_pipeline

        with self._lock:
            if kind not in self._pipes:
                pipe, model_id, _ = load_pipeline(kind, getattr(self, kind), self.dtype, None)
                pipe.set_progress_bar_config(disable=True)
                self._pipes[kind] = (pipe.to(self.device), model_id)
            return self._pipes[kind]

    @property
    def demo(self) -> dict:
        return {kind: getattr(self, kind) is None for kind in KINDS}

    def defaults(self, kind: str) -> dict:
        """The page's starting values for ``kind``: the demo's, or the model family's (from its model_index.json,
        read without loading weights: FLUX 1024x4096 and 28 steps, Wan 321 frames at 16 fps, ...)."""
        from cdgs_gen.apps.cli.loading import DEMO_DEFAULTS, model_family

        model = getattr(self, kind)
        return DEMO_DEFAULTS[kind] if model is None else model_family(kind, model, None).defaults


def _family_size(defaults: dict) -> dict:
    return {"width": defaults.get("width"), "height": defaults.get("height")}


def search_fields(text: str) -> dict:
    """The page's search box: one ``key=value`` a line (blank lines skipped) -> {key: value text}."""
    out = {}
    for line in (text or "").splitlines():
        if not line.strip():
            continue
        key, sep, value = line.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"search line {line.strip()!r} must look like key=value (a CDGSConfig field).")
        out[key.strip()] = value.strip()
    return out


@dataclass
class Settings:
    """One generation's inputs, as the page gives them (prompt lines: one per window region, left to right or in
    time, when there are several)."""

    kind: str = "panorama"
    prompt: str = "a wide landscape panorama"
    method: str = "cdgs"
    seed: int = 0
    steps: int = 20
    num_candidates: int | None = None  # None: the method's own (cdgs: the preset's population; baselines: 1)
    elite_fraction: float | None = None
    max_resample: int | None = None
    preset: str | None = None  # a CDGSConfig preset for the search (None: the pipeline's own)
    search: str = ""  # CDGSConfig fields on top, one ``key=value`` a line (values JSON), as cdgs-gen's --search
    width: int | None = 512  # panorama px (the demo's; None: the pipeline's default)
    height: int | None = 64
    num_frames: int = 49  # video
    preview_every: int = 2  # steps between previews

    def call_kwargs(self, demo: bool) -> dict:
        lines = [line.strip() for line in self.prompt.splitlines() if line.strip()]
        if not lines:
            raise ValueError("`prompt` is empty: type what to generate (one line, or one per region).")
        prompt = lines[0] if len(lines) == 1 else lines
        kw = dict(
            prompt=prompt,
            method=self.method,
            num_inference_steps=self.steps,
            num_candidates=self.num_candidates,
            elite_fraction=self.elite_fraction,
            max_resample=self.max_resample,
        )
        pairs = search_fields(self.search)
        if self.preset or pairs:  # every CDGSConfig field, by the resolution the CLI uses
            from cdgs_gen import search_from_options

            kw["search"] = search_from_options(self.preset or None, pairs)
        if len(lines) > 1:
            kw["prompt_layout"] = "width" if self.kind == "panorama" else "time"
        if demo:
            kw["guidance_scale"] = 1.0  # the demo models are exact
        if self.kind == "panorama":  # None: the pipeline's default (the parent's: one window)
            kw.update({k: v for k, v in dict(height=self.height, width=self.width).items() if v is not None})
        else:
            kw.update(num_frames=self.num_frames)
        return kw


@dataclass
class Run:
    """What one generation gives the page."""

    kind: str
    method: str
    output: object  # PIL image (panorama) or list of frames (video)
    file: Path  # the PNG / MP4 to download
    manifest: dict  # the line cdgs-gen would append to manifest.jsonl
    history: list | None
    previews: list = field(default_factory=list)  # (step, [per-candidate preview images])
    steps: int | None = None  # the schedule's length: a sequential run's prunes are labelled by window
    sequential: bool = False  # windows one after another (the default cdgs): history steps are window-steps
    spans: list = field(default_factory=list)  # the windows: [first, last] px (panorama) or frames (video)
    multidiffusion: int | None = None  # multidiffusion's window evaluations on the same plan (the planned cost)
    population: int = 1  # candidates B
    rank_by: str = "inversion"  # how the returned candidate was chosen: "inversion", "prunes" or "rendered"

    def lines(self) -> str:
        """What the page says under the result: the windows, which candidate came back and why, the done line."""
        m = self.manifest
        return "\n\n".join(
            [
                spans_line(self.kind, self.spans),
                returned_line(m["scores"], self.population, self.rank_by),
                done_line(m["seconds"], m["nfe_total"], self.multidiffusion),
            ]
        )


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"`{name}` must be an int >= {low}, got {value!r}.")
    return value


def generate(
    models: Models, settings: Settings, out_dir: Path, on_preview=None, on_progress=None, on_prune=None
) -> Run:
    """Runs one generation and writes its file; ``on_preview(step, images)`` gets each candidate's decoded Tweedie
    estimate every ``preview_every`` steps, ``on_prune(record)`` each prune's scores and survivors as it happens,
    ``on_progress(done, total)`` the search's progress. Raises ValueError (the pipeline's own message) for bad
    input, before any model work."""
    import torch

    if settings.kind not in KINDS:
        raise ValueError(f"`kind` must be one of {KINDS}, got {settings.kind!r}.")
    _check_int("seed", settings.seed, 0)
    _check_int("preview_every", settings.preview_every, 1)
    pipe, model_id = models.pipe(settings.kind)
    kw = settings.call_kwargs(models.demo[settings.kind])
    config = pipe.validate_call(**kw)  # every check, before any work: a ValueError names the argument
    b = config.population
    previews: list = []
    last: dict = {}

    def show(i, x0):
        images = _preview_images(pipe, settings.kind, x0)
        previews.append((i, images))
        on_preview(i, images)

    def estimate(p, i, x0):
        if on_preview is None:
            return
        if i % settings.preview_every == 0:
            show(i, x0)
            last.clear()
        else:  # kept: the last estimate is always shown (the strip's right end after the last window)
            last.update(i=i, x0=x0.clone())

    from cdgs_gen.apps.cli.generate import candidate_seed

    generators = [torch.Generator().manual_seed(candidate_seed(settings.seed, k)) for k in range(b)]
    start = time.perf_counter()
    with _reporting_progress(pipe, on_progress), _planned_cost() as planned:
        result = pipe(
            **kw,
            generator=generators,
            return_history=True,
            callback_on_estimate=estimate,
            callback_on_prune=None if on_prune is None else (lambda p, record: on_prune(record)),
        )
    if last:
        show(last["i"], last["x0"])
    seconds = time.perf_counter() - start
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{settings.kind}-{settings.method}-s{settings.seed}"
    if settings.kind == "panorama":
        output = result.images[0]
        file = out_dir / f"{stem}.png"
        output.save(file)
    else:
        from diffusers.utils import export_to_video

        output = result.frames[0]
        file = out_dir / f"{stem}.mp4"
        export_to_video(output, str(file), fps=models.defaults("video").get("fps", 8))
    manifest = {
        "kind": settings.kind,
        "prompt": kw["prompt"],
        "seed": settings.seed,
        "method": settings.method,
        "arguments": {k: v for k, v in kw.items() if k != "prompt"},
        "model": model_id,
        "file": file.name,
        "seconds": round(seconds, 4),
        "nfe": result.window_evaluations,
        "nfe_total": sum(result.window_evaluations.values()),
        "scores": None if result.scores is None else result.scores[0].tolist(),
    }
    sequential = config.effective_composition == "sequential"
    return Run(
        settings.kind,
        settings.method,
        output,
        file,
        manifest,
        result.history,
        previews,
        kw.get("num_inference_steps"),
        sequential,
        window_spans(pipe, settings.kind, kw),
        planned[0].multidiffusion if planned else None,
        b,
        "rendered" if config.renders_best_first else config.rank_by,
    )


def compare(models: Models, settings: Settings, methods: list[str], out_dir: Path) -> list[Run]:
    """The same prompt and seed with each method, in order (NFE and seconds in each run's manifest line)."""
    if not methods:
        raise ValueError("pick at least one method to compare.")
    return [generate(models, _replace(settings, method=m), out_dir) for m in methods]


def _replace(settings: Settings, **changes) -> Settings:
    from dataclasses import replace

    return replace(settings, **changes)


def page_message(error: Exception) -> str:
    """An error as the page shows it (plain text: Gradio's error badge shows markdown backticks literally)."""
    message = str(error) if isinstance(error, ValueError) else f"{type(error).__name__}: {error}"
    return message.replace("`", "'")


# -- the page ----------------------------------------------------------------------------------------------------


def page_handlers(models: Models, out_dir: Path):
    """The page's two actions as plain functions (the tests call them without a browser): ``generate(kind,
    prompt, method, seed, steps, candidates, elite_fraction, max_resample, size_a, size_b[, preset, search])``, a
    generator of page updates (previews while the search runs, then the result), and ``compare(kind, prompt,
    methods, seed, steps)``.
    Both turn any failure into ``gr.Error`` with the message (shown on the page, never a traceback)."""
    import gradio as gr

    demo = models.demo

    def settings_from(
        kind, prompt, method, seed, steps, candidates, elite, resample, a, b, preset=None, search="", borders=False
    ):
        size = dict(width=int(a), height=int(b)) if kind == "panorama" else dict(num_frames=int(a))
        from cdgs_gen import resolve_search, search_from_options

        try:  # a slider left at the method's own value is not a setting (a knob that cannot act would be refused)
            own = resolve_search(search_from_options(preset or None, search_fields(search)), method=method).config
        except ValueError:
            own = None  # the generation reports it
        knobs = dict(elite_fraction=float(elite), max_resample=int(resample))
        if own is not None:
            defaults = dict(elite_fraction=own.elite_fraction, max_resample=own.effective_max_resample)
            knobs = {k: (None if v == defaults[k] else v) for k, v in knobs.items()}
        return Settings(
            kind=kind,
            prompt=prompt,
            method=method,
            seed=int(seed),
            steps=int(steps),
            num_candidates=int(candidates),
            preset=preset or None,
            search=search or "",
            **knobs,
            **size,
        )

    def run_streaming(kind, *values, progress=gr.Progress()):  # noqa: B008 (Gradio's way to ask for a bar)
        """A generator for the page: previews while the search runs, then the result."""
        import queue

        settings = settings_from(kind, *values)
        updates: queue.Queue = queue.Queue()
        outcome: dict = {}

        def work():
            try:
                outcome["run"] = generate(
                    models,
                    settings,
                    out_dir,
                    on_preview=lambda i, images: updates.put(("preview", i, images)),
                    on_progress=lambda done, total: updates.put(("progress", done, total)),
                    on_prune=lambda record: updates.put(("prune", record, None)),
                )
            except Exception as error:  # shown on the page below
                outcome["error"] = error
            updates.put(("done", None, None))

        from cdgs_gen import resolve_search

        try:  # the progress unit: the resolved composition (a preset or a search field may change it)
            search = settings.call_kwargs(demo=True).get("search")
            sequential = resolve_search(search, method=settings.method).config.effective_composition == "sequential"
        except ValueError:  # the generation reports it
            sequential = False
        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        strip = None
        log: list[str] = []
        while True:
            what, a, b = updates.get()
            if what == "done":
                break
            if what == "progress":
                unit = "window-step" if sequential else "step"
                progress(a / max(1, b), desc=f"{unit} {a} of {b}")
                continue
            if what == "prune":
                log.append(prune_line(a, settings.steps, sequential))
            else:
                strip = population_strip(b, vertical=kind == "panorama")
            keep = gr.update()
            yield keep, strip, keep, keep, keep, "\n\n".join(log), keep, keep
        thread.join()
        if "error" in outcome:
            # the previous run's outputs and log go first: what stays beside the error is this run's
            yield None, None, None, None, None, "", "", None
            raise gr.Error(page_message(outcome["error"]))
        run = outcome["run"]
        views = None
        if kind == "panorama":  # shown enlarged pixel for pixel; the borders' copy for the toggle
            plain = shown_size(run.output)
            views = (plain, window_borders(plain, run.spans, plain.size[0] // run.output.size[0]))
        shown = (views[1] if borders_on(values) else views[0]) if views else str(run.file)
        chart = score_chart(run.history, run.steps, run.sequential)
        manifest = json.dumps(run.manifest)
        yield shown, strip, str(run.file), manifest, chart, "\n\n".join(log), run.lines(), views

    def borders_on(values) -> bool:
        return bool(values[12]) if len(values) > 12 else False

    def toggle_borders(show, views):
        """The result with or without its window borders (the two copies the run left in the page's state)."""
        return gr.update() if not views else views[1 if show else 0]

    def run_compare(kind, prompt, methods, seed, steps):
        settings = Settings(
            kind=kind,
            prompt=prompt,
            seed=int(seed),
            steps=int(steps),
            # a real model's panorama at its family's size (SD 512x4608, FLUX 1024x4096), as the form starts
            **({} if demo.get(kind) or kind != "panorama" else _family_size(models.defaults(kind))),
            **({"num_frames": 49} if kind == "video" else {}),
        )
        try:
            runs = compare(models, settings, list(methods), out_dir)
        except Exception as error:  # the message on the page, not a traceback
            raise gr.Error(page_message(error)) from None
        # each method's picture (a panorama, or a video's middle frame) with its name as the caption, not on it
        pictures = [run.output if kind == "panorama" else run.output[len(run.output) // 2] for run in runs]
        return [(shown_size(p), run.method) for p, run in zip(pictures, runs)], compare_table(runs)

    run_streaming.toggle_borders = toggle_borders
    return run_streaming, run_compare


def build(models: Models, out_dir: Path | None = None):
    """The Gradio Blocks of the app (not launched)."""
    import gradio as gr

    from cdgs_gen import CDGSConfig
    from cdgs_gen.config import PRESETS
    from cdgs_gen.pipelines.panorama_body import PANORAMA_METHODS
    from cdgs_gen.pipelines.video_body import VIDEO_METHODS

    out_dir = Path(out_dir or tempfile.mkdtemp(prefix="cdgs-app-"))
    demo = models.demo

    run_streaming, run_compare = page_handlers(models, out_dir)

    def tab(kind: str, methods: tuple[str, ...]):
        with gr.Row():
            with gr.Column():
                prompt = gr.Textbox(
                    label="prompt (several lines: one per region, "
                    + ("left to right)" if kind == "panorama" else "in time)"),
                    value="a wide landscape panorama" if kind == "panorama" else "a red subject moving",
                    lines=2,
                    elem_id=f"{kind}-prompt",
                )
                start = models.defaults(kind)
                if kind == "panorama":
                    a = gr.Number(label="width px", value=start["width"], precision=0)
                    b = gr.Number(label="height px", value=start["height"], precision=0)
                else:
                    a = gr.Number(label="frames (4k+1)", value=start["num_frames"], precision=0)
                    b = gr.Number(visible=False, value=0)
                method = gr.Dropdown(list(methods), value="cdgs", label="method")
                seed = gr.Number(label="seed", value=0, precision=0)
                first_steps = 20 if demo[kind] else start["num_inference_steps"]
                steps = gr.Slider(4, 100, value=first_steps, step=1, label="steps")
                defaults = CDGSConfig.preset(kind)  # the search's own defaults
                candidates = gr.Slider(1, 16, value=defaults.population, step=1, label="candidates B")
                elite = gr.Slider(0.05, 1.0, value=defaults.elite_fraction, step=0.05, label="elite fraction")
                resample = gr.Slider(
                    1, 20, value=defaults.effective_max_resample, step=1, label="max resample U (at the first step)"
                )
                preset = gr.Dropdown(["", *PRESETS], value="", label="search preset (blank: the pipeline's own)")
                search = gr.Textbox(
                    label="search fields: one key=value a line (any CDGSConfig field, values JSON)",
                    lines=2,
                    placeholder="composition=overlap\ninversion_steps=null",
                )
                borders = gr.Checkbox(
                    label="show the window borders", value=False, visible=kind == "panorama", elem_id=f"{kind}-borders"
                )
                button = gr.Button(f"Generate {kind}", variant="primary", elem_id=f"{kind}-generate")
            with gr.Column():
                # the pictures' captions sit above them, not on them (Gradio's label badge covers a corner)
                gr.Markdown(
                    "The search: each candidate's Tweedie estimate (one "
                    + ("row" if kind == "panorama" else "middle frame")
                    + " each), updated every two steps."
                )
                previews = gr.Image(show_label=False, type="pil", elem_id=f"{kind}-previews")
                download = gr.File(label="download")
                manifest = gr.Code(label="manifest line", language="json")
                chart = gr.Plot(label="scores at each prune", elem_id=f"{kind}-chart")
                log = gr.Markdown(label="prunes (bold: survived)", elem_id=f"{kind}-prunes")
        with gr.Row():  # the whole page's width: a wide panorama is shown as high as it can be
            with gr.Column():
                if kind == "panorama":
                    gr.Markdown(
                        "The panorama, enlarged pixel for pixel to at least 256 px high (the file is its size)."
                    )
                    result = gr.Image(show_label=False, type="pil", elem_id=f"{kind}-result")
                else:
                    result = gr.Video(show_label=False, elem_id=f"{kind}-result")
                status = gr.Markdown(elem_id=f"{kind}-status")
        views = gr.State(None)
        inputs = [gr.State(kind), prompt, method, seed, steps, candidates, elite, resample, a, b, preset, search]
        outputs = [result, previews, download, manifest, chart, log, status, views]
        button.click(run_streaming, [*inputs, borders], outputs)
        borders.change(run_streaming.toggle_borders, [borders, views], [result])

    with gr.Blocks(title="cdgs-gen") as page:
        gr.Markdown(
            "# cdgs-gen\nLong panoramas and videos from short-window models with Compositional Diffusion with "
            "Guided Search: a population of candidates, resampled and pruned by the model's own inversion curvature."
            + (" Running the bundled demo models (offline)." if all(demo.values()) else "")
        )
        with gr.Tab("Panorama"):
            tab("panorama", PANORAMA_METHODS)
        with gr.Tab("Video"):
            tab("video", VIDEO_METHODS)
        with gr.Tab("Compare"):
            with gr.Row():
                with gr.Column():
                    kind = gr.Radio(list(KINDS), value="panorama", label="kind")
                    prompt = gr.Textbox(label="prompt", value="a wide landscape panorama")
                    methods = gr.CheckboxGroup(
                        list(PANORAMA_METHODS), value=["multidiffusion", "cdgs"], label="methods (same seed)"
                    )
                    seed = gr.Number(label="seed", value=0, precision=0)
                    steps = gr.Slider(4, 100, value=20, step=1, label="steps")
                    button = gr.Button("Compare", variant="primary", elem_id="compare-run")
                with gr.Column():
                    gr.Markdown("The methods in the order picked (panoramas; videos' middle frames), each captioned.")
                    stacked = gr.Gallery(show_label=False, columns=1, elem_id="compare-result")
                    table = gr.Markdown()
            button.click(run_compare, [kind, prompt, methods, seed, steps], [stacked, table])
    page.queue(default_concurrency_limit=1)  # one generation at a time; a second request waits its turn
    return page


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cdgs-gen app", description=__doc__)
    parser.add_argument("--model", default=None, help="panorama checkpoint (default: the bundled demo model)")
    parser.add_argument("--video-model", default=None, help="video checkpoint (default: the bundled demo model)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    parser.add_argument("--port", type=int, default=7860)
    parser.add_argument("--share", action="store_true", help="a public Gradio link (off: 127.0.0.1 only)")
    args = parser.parse_args(argv)
    try:
        import gradio  # noqa: F401
    except ImportError:
        print(f"cdgs-gen: error: {INSTALL_HINT}", file=sys.stderr)
        return 2
    models = Models(panorama=args.model, video=args.video_model, device=args.device, dtype=args.dtype)
    build(models).launch(server_name="127.0.0.1", server_port=args.port, share=args.share)
    return 0


if __name__ == "__main__":
    sys.exit(main())
