"""``cdgs-gen``: batch generation of panoramas and long videos from a prompt file.

    cdgs-gen panorama --prompts prompts/panorama.txt --model stabilityai/stable-diffusion-2-base --method cdgs \\
        --width 4608 --seeds 0-9 --out runs/pano
    cdgs-gen video --prompts prompts/video.jsonl --model zai-org/CogVideoX-2b --num-frames 349 --out runs/video
    accelerate launch -m cdgs_gen.apps.cli panorama ...      # the same job split over every GPU / node
    cdgs-gen panorama --prompts prompts/panorama.txt --out runs/demo   # no --model: the bundled demo model, offline
    cdgs-gen app                                                       # the web page (pip install "cdgs-gen[app]")

Items are (prompt line, seed) pairs. Every item has a deterministic seed (the line's ``seed``, or each of
``--seeds``) and a stable id ``p<line>-s<seed>`` that names its file; nothing is derived from the prompt text. A
file is written to a temporary name and renamed; its line is appended to ``manifest.jsonl`` only after the rename,
under a file lock, so killing the process at any moment (kill -9 included) loses at most the item in flight, never
leaves a half-written output under its final name, and never a manifest line without its file. Rerunning the same
command skips the items already in the manifest whose file exists. Each manifest line carries a ``key``: a hash of
everything that makes the item (prompt, seed, every generation argument, model, revision, scheduler); a rerun into
the same folder with other arguments is refused before any work, naming the first differing item (one folder holds
one setting, so its manifest never lies). Under ``accelerate launch`` the items are dealt to processes by index (no
duplicates, the same seeds however the work is split) and all append to one manifest. Any number of independent
processes may share one ``--out``: each item is claimed (an exclusive ``.claims/<id>.claim``) before it is computed,
so it is computed once; a claim left by a killed process is taken over. Every bad input is one line on stderr and
exit code 2 before the model loads or the output folder is made.

The package, by stage: :mod:`.prompts` (prompt files, anchors, seeds, items), :mod:`.loading` (pipeline, scheduler,
memory), :mod:`.generate` (one item: its arguments, key and file), :mod:`.store` (the output folder: atomic writes,
manifest, claims), :mod:`.processes` (rank, collectives), :mod:`.interrupts` (Ctrl-C and
SIGTERM) and :mod:`.command` (the parser and the run).
"""

from __future__ import annotations

# The names load on first use (PEP 562): the entry point below installs the Ctrl-C / SIGTERM handlers before torch,
# diffusers and the pipelines load (seconds), so an interrupt at start-up is one line too.
_NAMES = {
    "errors": ["CLIError"],
    "generate": ["PANORAMA_METHODS", "VIDEO_METHODS", "candidate_seed", "generate_item", "item_key", "key_arguments"],
    "loading": ["DECODE_BYTES", "SEARCH_COPIES", "check_memory", "load_pipeline", "memory_needed"],
    "command": ["build_parser", "run"],
    "prompts": ["Item", "PromptLine", "build_items", "parse_prompt_file", "parse_seeds", "shard"],
    "store": ["CLAIMS", "atomic_path", "claim", "finished_ids", "release"],
}
_HOME = {name: module for module, names in _NAMES.items() for name in names}


def main(argv: list[str] | None = None) -> int:
    """``cdgs-gen``: returns the exit code (0 done, 2 a refused input, 130 / 143 interrupted by Ctrl-C / SIGTERM)."""
    from . import interrupts

    previous = interrupts.install()
    try:
        from .command import main as command_main
    except interrupts.Interrupted as error:  # while the libraries load: nothing started
        print(interrupts.message(error), flush=True, file=__import__("sys").stderr)
        return error.exit_code
    finally:
        interrupts.restore(previous)
    return command_main(argv)


def __getattr__(name: str):
    import importlib

    if name in _HOME:
        return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "CLAIMS",
    "DECODE_BYTES",
    "PANORAMA_METHODS",
    "SEARCH_COPIES",
    "VIDEO_METHODS",
    "CLIError",
    "Item",
    "PromptLine",
    "atomic_path",
    "build_items",
    "build_parser",
    "candidate_seed",
    "check_memory",
    "claim",
    "finished_ids",
    "generate_item",
    "item_key",
    "key_arguments",
    "load_pipeline",
    "main",
    "memory_needed",
    "parse_prompt_file",
    "parse_seeds",
    "release",
    "run",
    "shard",
]
