"""The command line: the parser, the per-kind defaults, and the run (resume checks, items dealt to processes or run
together, the final wait)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path

from cdgs_gen.apps.manifest import MANIFEST
from cdgs_gen.config import PRESETS
from cdgs_gen.resampling import SCHEDULER_CHOICES

from . import interrupts
from .errors import CLIError
from .generate import (
    PANORAMA_METHODS,
    VIDEO_METHODS,
    generate_item,
    item_key,
    key_arguments,
    resolve_item,
    search_pairs,
    validate,
)
from .interrupts import PROGRESS, deferred
from .loading import DEMO_DEFAULTS, check_demo_sizes, check_device, choose_scheduler, load_pipeline, model_family
from .processes import collective, crash_point, process_rank
from .prompts import Item, build_items, check_generation_args, parse_prompt_file, parse_seeds, shard
from .store import (
    append_manifest,
    check_out,
    claim,
    clean_partials,
    clean_stale_claims,
    drop_own,
    finished_ids,
    finished_rows,
    make_out,
    release,
    remove_empty_claims,
)


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose errors are one line (``cdgs-gen: error: ...``, exit 2), like every other refused input."""

    def error(self, message):
        self.exit(2, f"cdgs-gen: error: {self.prog}: {message}\n")


DESCRIPTION = """\
Long, coherent panoramas and videos from a prompt file, with Compositional Diffusion with Guided Search (CDGS) on
a diffusers model (Stable Diffusion, SDXL, FLUX.1, SD3.5; CogVideoX, Wan, LTX-Video). One output per (prompt line,
seed), written with a manifest; rerunning the same command resumes where a run stopped.

  cdgs-gen panorama --prompts prompts/demo_panorama.txt --out runs/demo     # the bundled demo model, offline
  cdgs-gen panorama --prompts prompts/panorama.txt --model stabilityai/stable-diffusion-2-base --out runs/pano
  cdgs-gen video --prompts prompts/video.jsonl --model zai-org/CogVideoX-2b --num-frames 349 --out runs/video
  accelerate launch -m cdgs_gen.apps.cli panorama ...                       # over every GPU and node
  cdgs-gen app                                     # the web page (pip install "cdgs-gen[app]")

'cdgs-gen panorama --help' and 'cdgs-gen video --help' list each kind's options."""


def build_parser() -> argparse.ArgumentParser:
    from cdgs_gen import __version__

    parser = _OneLineParser(
        prog="cdgs-gen", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"cdgs-gen {__version__}")
    sub = parser.add_subparsers(dest="kind", required=True, metavar="{panorama,video,app}")
    for kind in ("panorama", "video"):
        p = sub.add_parser(kind, help=f"generate {kind}s from a prompt file")
        p.add_argument("--prompts", type=Path, required=True, help=".txt (one prompt a line) or .jsonl")
        p.add_argument("--model", default=None, help="hub id or local folder (default: the bundled demo model)")
        p.add_argument("--revision", default=None)
        p.add_argument(
            "--method",
            default=None,
            help=f"one of {PANORAMA_METHODS if kind == 'panorama' else VIDEO_METHODS} (default: the search's, cdgs)",
        )
        p.add_argument(
            "--preset",
            default=None,
            choices=list(PRESETS),
            help="the search's settings: a CDGSConfig preset (default: this package's, CDGSConfig.panorama())",
        )
        p.add_argument(
            "--search",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="a CDGSConfig field on top of the preset, repeated (values are JSON: --search composition=overlap "
            "--search inversion_steps=null); a .jsonl line may carry a 'search' object and a 'preset'",
        )
        p.add_argument("--seeds", default="0", help="e.g. 0-9, 3 or 1,4,7 (default 0)")
        p.add_argument("--out", type=Path, required=True)
        p.add_argument(
            "--num-candidates", type=int, default=None, help="population B (default: the search's; 4 for cdgs, else 1)"
        )
        p.add_argument(
            "--scheduler",
            default=None,
            choices=list(SCHEDULER_CHOICES),
            help="build this scheduler from the checkpoint's scheduler config (default: the checkpoint's own when the "
            "search supports it, else DDIM for SD / CogVideoX-DDIM for CogVideoX, with one logged line)",
        )
        p.add_argument(
            "--steps", type=int, default=None, help="denoising steps (default: the family's, e.g. 50 SD, 28 FLUX)"
        )
        p.add_argument("--guidance-scale", type=float, default=None)
        p.add_argument("--negative-prompt", default=None)
        p.add_argument("--stride", type=int, default=None)
        if kind == "panorama":
            p.add_argument("--width", type=int, default=None, help="px (default 4608 SD, 4096 SDXL / FLUX / SD3)")
            p.add_argument("--height", type=int, default=None, help="px (default 512 SD, 1024 SDXL / FLUX / SD3)")
            p.add_argument("--circular", action="store_true", help="360-degree panorama")
        else:
            p.add_argument("--num-frames", type=int, default=None, help="4k+1 (default 349 CogVideoX, 321 Wan)")
            p.add_argument("--height", type=int, default=None, help="px (default: the model's, 480 for Wan)")
            p.add_argument("--width", type=int, default=None, help="px (default: the model's, 832 for Wan)")
            p.add_argument("--fps", type=int, default=None, help="default: the family's (CogVideoX 8, Wan 16)")
            p.add_argument(
                "--stream",
                action="store_true",
                help="generate each video in chunks and write its frames as they are final (flat memory at any "
                "length; one video per item)",
            )
        p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 ... (default: accelerate's device)")
        p.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
        p.add_argument("--cpu-offload", action="store_true", help="enable_model_cpu_offload()")
        p.add_argument("--vae-tiling", action="store_true", help="vae.enable_tiling()")
        p.add_argument("--max-batch-windows", type=int, default=None)
        p.add_argument("--compile", action="store_true", help="torch.compile the denoiser")
        p.add_argument(
            "--parallel",
            default="items",
            choices=["items", "candidates", "windows"],
            help="under accelerate launch: deal whole items to processes (default), or run each item on all of them "
            "(its candidates, or its windows, split between the processes; process 0 writes)",
        )
        p.add_argument(
            "--allow-absolute-paths",
            action="store_true",
            help="let jsonl anchor files (image, video, keyframes) be absolute paths outside the prompt file's folder",
        )
    # dispatched in main() before parsing (its own parser); listed here for --help
    sub.add_parser("app", help="the web page (pip install \"cdgs-gen[app]\"; 'cdgs-gen app --help')")
    return parser


def _defaults(kind: str, args, defaults: dict) -> dict:
    """The generation arguments of the flags (None: the family's ``defaults``; 0 is a value, and refused like any bad
    one)."""
    method = args.method
    allowed = PANORAMA_METHODS if kind == "panorama" else VIDEO_METHODS
    if method is not None and method not in allowed:
        raise CLIError(f"--method must be one of {allowed}, got {method!r}.")

    def given(value, default):
        return default if value is None else value

    base = {
        "method": method,  # None: resolved per item (resolve_item), with the item's own search
        "num_candidates": args.num_candidates,
        "num_inference_steps": given(args.steps, defaults["num_inference_steps"]),
        "guidance_scale": given(args.guidance_scale, defaults["guidance_scale"]),
        "negative_prompt": args.negative_prompt,
        "stride": args.stride,
    }
    if kind == "panorama":
        base["height"] = given(args.height, defaults["height"])
        base["width"] = given(args.width, defaults["width"])
    else:
        base["num_frames"] = given(args.num_frames, defaults["num_frames"])
        for name in ("height", "width"):  # None: the model's own frame size
            if getattr(args, name) is not None:
                base[name] = getattr(args, name)
        args.fps = given(args.fps, defaults["fps"])
    if args.preset is not None:
        base["preset"] = args.preset
    if args.search:
        base["search"] = search_pairs(args.search)
    flags = {"num_inference_steps": "--steps"}
    check_generation_args(base, lambda name: flags.get(name, "--" + name.replace("_", "-")))
    for name in ("max_batch_windows", "fps"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            raise CLIError(f"--{name.replace('_', '-')} must be >= 1, got {value}.")
    return base


def _check_resume(kind, items, args, out, model_id, revision, scheduler) -> None:
    """Items already in the folder must have been made with the same generation arguments: a rerun with another
    --method (or any other argument) into the same --out is refused, naming the first such item (mixing two
    settings in one folder would make its manifest lie)."""
    done = finished_rows(out)
    for item in items:
        row = done.get(item.id)
        if row is None:
            continue
        kw = key_arguments(kind, item, args)
        key = item_key(kind, item, kw, model_id, revision, scheduler)
        if row.get("key") != key:
            before = row.get("arguments", {})
            changed = sorted(k for k in set(before) | set(kw) if before.get(k) != kw.get(k))
            what = ", ".join(f"{k} {before.get(k)!r} there, {kw.get(k)!r} now" for k in changed[:3]) or "model"
            raise CLIError(
                f"{out} already holds {item.id} made with other generation arguments ({what}); use another --out "
                "or remove that folder's items."
            )


def run(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    kind = args.kind
    family = None if args.model is None else model_family(kind, args.model, args.revision)
    lines = parse_prompt_file(args.prompts, kind, args.allow_absolute_paths)
    seeds = parse_seeds(args.seeds)
    base = _defaults(kind, args, DEMO_DEFAULTS[kind] if family is None else family.defaults)
    items = build_items(lines, seeds, base)
    PROGRESS.item_ids = {item.id for item in items}
    for item in items:
        check_generation_args(item.args, lambda name, item=item: f"item {item.id}: {name}")
        resolve_item(kind, item)
    if family is None:  # after the generic checks: a 0 is "must be >= 1" first
        check_demo_sizes(kind, args, lines, args.prompts)
    check_out(args.out)
    check_device(args.device)
    import torch
    from accelerate import PartialState

    from cdgs_gen import join_process_group

    # the launcher's process group (gloo on the CPU, NCCL for CUDA) is joined first; accelerate then adopts it
    join_process_group(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    state = PartialState(cpu=args.device == "cpu")
    if args.parallel != "items" and state.num_processes == 1:
        print(f"cdgs-gen: --parallel {args.parallel} on one process: nothing to split, each item runs whole.")
    PROGRESS.stage = "loading the model"
    pipe, model_id, revision = load_pipeline(kind, args.model, args.dtype, args.revision, family)
    choose_scheduler(pipe, kind, args.scheduler, family)
    validate(pipe, kind, items, args)
    if args.out.is_dir():
        _check_resume(kind, items, args, args.out, model_id, revision, type(pipe.scheduler).__name__)

    device = args.device or str(state.device)
    if args.cpu_offload:
        pipe.enable_model_cpu_offload(device=device)
    else:
        pipe.to(device)
    if args.vae_tiling:
        pipe.vae.enable_tiling()
    if args.compile:
        import torch

        name = "unet" if hasattr(pipe, "unet") else "transformer"
        setattr(pipe, name, torch.compile(getattr(pipe, name)))

    if state.is_local_main_process:  # each item's planned window evaluations, before its bar (one line per item)
        _show_planned_cost()
    PROGRESS.stage, PROGRESS.out = "preparing the output folder", args.out
    if state.is_main_process:
        make_out(args.out)
        clean_partials(args.out)
        clean_stale_claims(args.out)
    collective("waiting for process 0 to prepare the output folder", state.wait_for_everyone)
    from cdgs_gen.parallel import leave_process_group

    PROGRESS.stage = "generating"
    try:
        code = _run_items(pipe, kind, items, args, state, device, model_id, revision)
    except BaseException:
        leave_process_group(wait=False)
        raise
    finally:
        remove_empty_claims(args.out)
    leave_process_group()  # after _finish_run's wait: every process leaves the group together
    return code


def _show_planned_cost() -> None:
    """The pipelines log each run's planned window evaluations (against multidiffusion's) at INFO: shown here."""
    import logging

    class CurrentStderr(logging.StreamHandler):
        """Writes to whatever ``sys.stderr`` is when a line is logged (a caller may have replaced it since)."""

        _cdgs_cli = True

        def emit(self, record):
            self.stream = sys.stderr
            super().emit(record)

    log = logging.getLogger("cdgs_gen.pipelines.call")
    if not any(getattr(h, "_cdgs_cli", False) for h in log.handlers):
        handler = CurrentStderr()
        handler.setFormatter(logging.Formatter("cdgs-gen: %(message)s"))
        log.addHandler(handler)
    log.setLevel(logging.INFO)


def _run_items(pipe, kind: str, items: list[Item], args, state, device: str, model_id: str, revision) -> int:
    """Every item not done yet: dealt to the processes (``--parallel items``) or run by all of them together."""
    ids = {item.id for item in items}
    done = finished_ids(args.out) & ids
    if done and state.is_main_process:
        print(f"cdgs-gen: resuming: {len(done)} of {len(items)} items already done.")
    if args.parallel != "items" and state.num_processes > 1:
        _run_items_together(pipe, kind, [i for i in items if i.id not in done], args, device, model_id, revision)
        return _finish_run(state, args, ids, items)
    mine = [i for i in shard(items, state.process_index, state.num_processes) if i.id not in done]
    where = f" [process {state.process_index}]" if state.num_processes > 1 else ""
    for count, item in enumerate(mine, 1):
        # one bar per item (windows x steps, the search's phase in its postfix), left on screen when done
        show = state.is_local_main_process or state.num_processes == 1
        _item_bar(pipe, f"{item.id} ({count}/{len(mine)}){where}", show)
        # claimed before it is computed, then checked again (another process may have finished it between our
        # reading the manifest and claiming): any number of processes on one folder compute each item once
        if not claim(args.out, item.id):
            continue
        if item.id in finished_ids(args.out):
            release(args.out, item.id)
            continue
        PROGRESS.current = item.id
        try:
            crash_point("claimed")
            row = generate_item(pipe, kind, item, args, device, args.out, model_id, revision)
            with deferred():  # a signal here waits for the line to be whole
                append_manifest(args.out, row)
        except OSError as error:
            raise CLIError(f"cannot write {item.id} into {args.out}: {error.strerror or error}.") from None
        finally:
            crash_point("appended")
            release(args.out, item.id)
        PROGRESS.current = None  # left set when a signal stops the item: the interrupt's line names it
    return _finish_run(state, args, ids, items)


def _item_bar(pipe, label: str, show: bool) -> None:
    """The pipeline's own progress bar is the item's bar: labelled with the item, kept on screen when it ends."""
    config = dict(getattr(pipe, "_progress_bar_config", {}))
    config.update(desc=label, leave=True)
    if not show:
        config["disable"] = True
    pipe.set_progress_bar_config(**config)


def _finish_run(state, args, ids, items) -> int:
    collective("waiting for every process to finish", state.wait_for_everyone)
    if state.is_main_process:
        count = len(finished_ids(args.out) & ids)
        print(f"cdgs-gen: {count} of {len(items)} items in {args.out / MANIFEST}")
    return 0


def _run_items_together(pipe, kind: str, todo: list[Item], args, device: str, model_id: str, revision) -> None:
    """``--parallel candidates|windows``: every process takes part in every item, one item at a time. Process 0
    claims each item (other jobs may share the folder), tells the others whether to run it, and writes it."""
    import torch.distributed as dist

    main = process_rank() == 0
    for count, item in enumerate(todo, 1):
        _item_bar(pipe, f"{item.id} ({count}/{len(todo)}) [--parallel {args.parallel}]", main)  # process 0's bar
        go = [None]
        claimed = False
        try:
            if main:
                claimed = go[0] = claim(args.out, item.id)
                if go[0] and item.id in finished_ids(args.out):
                    go[0] = False
            collective(f"agreeing on item {item.id}", lambda: dist.broadcast_object_list(go, src=0))
            if not go[0]:
                continue
            PROGRESS.current = item.id
            row = generate_item(pipe, kind, item, args, device, args.out, model_id, revision)
            crash_point("item-generated")  # process 0 writes the manifest line while the others go on
            if main:
                with deferred():
                    append_manifest(args.out, row)
        except OSError as error:
            raise CLIError(f"cannot write {item.id} into {args.out}: {error.strerror or error}.") from None
        finally:  # a failed item (a lost peer included) releases its claim
            if claimed:
                release(args.out, item.id)
        PROGRESS.current = None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["app"]:  # the web page (an optional extra): cdgs_gen.apps.app
        from cdgs_gen.apps.app import main as app_main

        return app_main(argv[1:])
    from cdgs_gen.parallel import ProcessGroupBroke

    previous = interrupts.install()
    PROGRESS.reset()
    try:
        return run(argv)
    except (interrupts.Interrupted, KeyboardInterrupt) as error:
        if isinstance(error, KeyboardInterrupt):  # raised where our handler was not installed (not the main thread)
            error = interrupts.Interrupted(signal.SIGINT)
        if PROGRESS.out is not None:  # whatever a finally on the way out could not release
            drop_own(PROGRESS.out)
        if os.environ.get("RANK", "0") == "0":  # one line for the job, from its first process
            print(interrupts.message(error), file=sys.stderr)
        return error.exit_code
    except SystemExit as exit_:  # argparse: --help (0) or a one-line usage error (2)
        return int(exit_.code or 0)
    except CLIError as error:
        print(f"cdgs-gen: error: {error}", file=sys.stderr)
        return 2
    except ProcessGroupBroke as error:  # a lost peer, in the CLI's collectives or the search's
        print(f"cdgs-gen: error: {error}", file=sys.stderr)
        return 1
    finally:
        interrupts.restore(previous)
