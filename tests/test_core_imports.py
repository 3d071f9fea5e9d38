"""The core knows tensors and callables: importing it loads no UNet, transformer or text encoder, no core module names
a model class, and none imports the packages built on it (pipelines, eval).

Every module under ``cdgs_gen/`` is core unless it is listed in ``NOT_CORE`` with the reason; a new module is core
by default, so the check grows with the package.
"""

import ast
import subprocess
import sys
from pathlib import Path

FORBIDDEN_MODULES = ("transformers", "diffusers.models.unets", "diffusers.models.transformers", "open_clip", "lpips")
MODEL_CLASSES = ("UNet2DConditionModel", "CogVideoXTransformer3DModel", "CLIPTextModel", "T5EncoderModel")
CONSUMERS = ("cdgs_gen.pipelines", "cdgs_gen.eval", "transformers", "open_clip", "lpips")
PACKAGE = Path(__file__).resolve().parents[1] / "cdgs_gen"
NOT_CORE = {
    "cli.py": "the application: it loads pipelines by design",
    "app.py": "the web page, an application like the CLI: it loads pipelines by design",
    "synthetic/models.py": "the demo models themselves (closed-form stand-ins for UNet, transformer, text encoder)",
    "synthetic/__init__.py": "the demo loaders: they load the demo pipelines lazily, by name",
    "testing/tiny_components.py": "test fixtures: tiny UNet / transformer / text encoder built from configs",
    "testing/fit_demo_models.py": "fits the demo models' weights: builds their text encoders and denoisers",
    "testing/train_demo_models.py": "trains the demo networks (a UNet2DConditionModel, a CogVideoXTransformer3DModel)",
}


def core_modules() -> list[Path]:
    every = sorted(PACKAGE.rglob("*.py"))
    return [p for p in every if p.relative_to(PACKAGE).as_posix() not in NOT_CORE]


def test_the_exceptions_exist_and_the_core_is_most_of_the_package():
    for name in NOT_CORE:
        assert (PACKAGE / name).is_file(), name
    core = {p.relative_to(PACKAGE).as_posix() for p in core_modules()}
    assert {"search.py", "compositor.py", "pruning.py", "resampling.py", "windows.py", "multiscale.py"} <= core
    assert {"synthetic/worlds.py", "toy/chain.py", "toy/mixture.py", "__init__.py"} <= core


def test_importing_the_core_loads_no_model_code():
    modules = ["cdgs_gen"] + [
        "cdgs_gen." + p.relative_to(PACKAGE).with_suffix("").as_posix().replace("/", ".").removesuffix(".__init__")
        for p in core_modules()
        if p.name != "__init__.py" or p.parent != PACKAGE
    ]
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        f"bad = [m for m in sys.modules if m.startswith({FORBIDDEN_MODULES!r}) or m.startswith({CONSUMERS[:2]!r})]\n"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()
    assert out == ""


def test_core_sources_name_no_model_class_and_import_no_consumer():
    for path in core_modules():
        text = path.read_text()
        for name in MODEL_CLASSES:
            assert name not in text, (path, name)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            else:
                continue
            for name in names:
                assert not name.startswith(CONSUMERS), (path, name)
