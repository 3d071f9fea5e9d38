"""The layers are folders (docs/architecture.md). A module's layer is the top-level folder it lives in, and each layer
imports only the layers below it:

    cdgs_gen/   the core: tensors, window plans and one window-denoiser callable; imports no other layer
    pipelines/  the diffusers pipelines (cdgs_gen.pipelines): the core
    testing/    fixtures: tiny components, tokenizers, real checkpoint configs (cdgs_gen.testing): core, pipelines
    synthetic/  the synthetic worlds, the bundled demo models and their builders (cdgs_gen.synthetic): core,
                pipelines, testing
    apps/       cdgs-gen, its page, the manifest format (cdgs_gen.apps): core, pipelines, testing, synthetic
    eval/       metrics, cdgs-eval and the benchmarks (cdgs_gen.eval): any layer

Importing the core loads no UNet, transformer or text encoder, and no core source names a model class. No two
project modules import each other. A new module gets its folder's rule without an edit here.
"""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from setup import LAYERS  # noqa: E402  (the installed name of every layer folder, from the one place that maps them)

FOLDER_OF = {name: folder for name, folder in LAYERS.items()}
ALLOWED = {
    "cdgs_gen": set(),
    "cdgs_gen.pipelines": {"cdgs_gen"},
    "cdgs_gen.testing": {"cdgs_gen", "cdgs_gen.pipelines"},
    "cdgs_gen.synthetic": {"cdgs_gen", "cdgs_gen.pipelines", "cdgs_gen.testing"},
    "cdgs_gen.apps": {"cdgs_gen", "cdgs_gen.pipelines", "cdgs_gen.testing", "cdgs_gen.synthetic"},
    "cdgs_gen.eval": set(LAYERS),
}
MODEL_CODE = ("transformers", "diffusers.models.unets", "diffusers.models.transformers", "open_clip", "lpips")
MODEL_CLASSES = ("UNet2DConditionModel", "CogVideoXTransformer3DModel", "CLIPTextModel", "T5EncoderModel")


def modules() -> dict[str, Path]:
    """Every project module by its installed name."""
    found = {}
    for layer, folder in LAYERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            name = ".".join((layer, *parts)).removesuffix(".__init__")
            found[name] = path
    return found


def layer_of(module: str) -> str:
    """The layer a dotted name belongs to: the longest layer name it starts with."""
    return max((layer for layer in LAYERS if module == layer or module.startswith(layer + ".")), key=len)


def imported(name: str, path: Path) -> set[str]:
    """The project modules a module imports, at any depth of its code (lazy imports in functions included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    [*package.split(".")[: len(package.split(".")) - node.level + 1], *filter(None, [base])]
                )
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        out |= {t for t in targets if t == "cdgs_gen" or t.startswith("cdgs_gen.")}
    return out


def test_every_layer_folder_exists_and_the_core_holds_the_search():
    for folder in LAYERS.values():
        assert (ROOT / folder / "__init__.py").is_file(), folder
    core = {n for n in modules() if layer_of(n) == "cdgs_gen"}
    assert {"cdgs_gen.search", "cdgs_gen.compositor", "cdgs_gen.pruning", "cdgs_gen.resampling"} <= core
    assert not any(n.startswith(("cdgs_gen.cli", "cdgs_gen.app")) for n in core)


def test_each_layer_imports_only_the_layers_below_it():
    everything = modules()
    bad = []
    for name, path in everything.items():
        layer = layer_of(name)
        for target in imported(name, path):
            if target in everything or target in LAYERS:
                other = layer_of(target)
                if other != layer and other not in ALLOWED[layer]:
                    bad.append(f"{name} imports {target} ({layer} may import {sorted(ALLOWED[layer])})")
    assert not bad, "\n".join(bad)


def test_no_two_modules_import_each_other():
    everything = modules()
    edges = {
        name: {t for t in imported(name, path) if t in everything and t != name} for name, path in everything.items()
    }

    def package_of(module: str) -> str:  # a package's __init__ re-exporting its own modules is not a cycle
        return module if everything[module].name == "__init__.py" else ""

    mutual = sorted(
        f"{a} <-> {b}"
        for a, targets in edges.items()
        for b in targets
        if a < b
        and a in edges.get(b, ())
        and not (b.startswith(package_of(a) + ".") or a.startswith(package_of(b) + "."))
    )
    assert not mutual, mutual


def test_importing_the_core_loads_no_model_code_and_no_other_layer():
    core = [n for n in modules() if layer_of(n) == "cdgs_gen"]
    others = tuple(layer for layer in LAYERS if layer != "cdgs_gen")
    code = (
        "import importlib, sys\n"
        f"for m in {core!r}: importlib.import_module(m)\n"
        f"bad = [m for m in sys.modules if m.startswith({MODEL_CODE!r}) or m.startswith({others!r})]\n"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()
    assert out == ""


def test_core_sources_name_no_model_class():
    for name, path in modules().items():
        if layer_of(name) == "cdgs_gen":
            text = path.read_text()
            for model_class in MODEL_CLASSES:
                assert model_class not in text, (path, model_class)


def test_no_project_module_is_over_600_lines():
    """Small modules (the brief): a module that grows past 600 lines is split where its parts meet."""
    long = {name: n for name, path in modules().items() if (n := len(path.read_text().splitlines())) > 600}
    assert not long, f"modules over 600 lines: {long}"
