"""The distribution installs every package of every layer folder under its ``cdgs_gen`` name (found by walking the
tree, as setup.py finds them), with the demo models' weights and the checkpoint configs, both as a wheel and
editable."""

import json
import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from setup import LAYERS  # noqa: E402  (layer folder -> installed name: the one map kept by hand)


def tree_packages() -> dict[str, str]:
    """Every package in the source tree (a folder with an ``__init__.py`` under a layer folder), by installed name,
    with its folder relative to the repository: found by walking, so a new sub-folder is checked without an edit."""
    found = {}
    for name, folder in LAYERS.items():
        for init in sorted((ROOT / folder).rglob("__init__.py")):
            parts = init.parent.relative_to(ROOT / folder).parts
            found[".".join((name, *parts))] = init.parent.relative_to(ROOT).as_posix()
    return found


DATA_FILES = (  # package data the demo and the checkpoint configs need
    "panorama/unet/config.json",
    "panorama/unet/diffusion_pytorch_model.safetensors",
    "panorama/tokenizer/tokenizer.json",
    "video/transformer/diffusion_pytorch_model.safetensors",
    "video/tokenizer/tokenizer.json",
)
PROBE = (
    "import importlib, json, sys;"
    "names = json.loads(sys.argv[1]);"
    "from cdgs_gen.synthetic import DEMO_DIR;"
    "from cdgs_gen.testing import load_checkpoint_config; assert load_checkpoint_config('sd2_base')['unet'];"
    f"missing = [p for p in {DATA_FILES!r} if not (DEMO_DIR / p).is_file()];"
    "assert not missing, missing;"
    "print(json.dumps({n: importlib.import_module(n).__file__ for n in names}))"
)


def _copy_source(dst: Path) -> Path:
    # the source tree only: a virtual environment kept in the checkout (.venv) is gigabytes, copied twice per run
    ignore = shutil.ignore_patterns(
        ".git", "build", "*.egg-info", "__pycache__", ".pytest_cache", ".ruff_cache", "runs", ".venv", "venv", ".tox"
    )
    shutil.copytree(ROOT, dst, ignore=ignore)
    return dst


@pytest.mark.parametrize("editable", [False, True], ids=["wheel", "editable"])
def test_install_maps_pipelines_and_eval_into_the_package(tmp_path, editable):
    src = _copy_source(tmp_path / "src")
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=False, with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    # The dependencies (and pip, setuptools, wheel) come from the environment running the tests, whatever it is: a
    # plain path entry makes its packages importable without running its .pth files, so its own cdgs_gen install
    # stays out of sight. (system_site_packages=True would give the *base* interpreter's packages, which a fresh
    # virtual environment's python does not have.)
    child_site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    parent = [p for p in sys.path if p.endswith(("site-packages", "dist-packages")) and Path(p).is_dir()]
    (Path(child_site) / "_test_parent_environment.pth").write_text("\n".join(parent) + "\n")
    cmd = [str(python), "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index", "-q"]
    cmd += ["-e", str(src)] if editable else [str(src)]
    subprocess.run(cmd, check=True, cwd=tmp_path)
    packages = tree_packages()
    assert {"cdgs_gen", "cdgs_gen.apps.cli", "cdgs_gen.eval.functional", "cdgs_gen.eval.benchmarks"} <= set(packages)
    probe = [str(python), "-c", PROBE, json.dumps(sorted(packages))]
    out = subprocess.run(probe, check=True, cwd=tmp_path, capture_output=True, text=True)
    files = {k: Path(v) for k, v in json.loads(out.stdout).items()}
    assert set(files) == set(packages)
    for name, folder in packages.items():
        if editable:  # each package is its source folder
            assert files[name] == src / folder / "__init__.py", name
        else:  # each package is installed, at the place its name says
            assert env_dir in files[name].parents, (name, files[name])
            assert files[name].parent.as_posix().endswith("/" + name.replace(".", "/")), (name, files[name])
