"""The distribution installs cdgs_gen (with cdgs_gen.testing and its checkpoint configs), cdgs_gen.pipelines,
cdgs_gen.eval and cdgs_gen.eval.benchmarks, both as a wheel and editable."""

import shutil
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROBE = (
    "import json, cdgs_gen, cdgs_gen.pipelines, cdgs_gen.eval, cdgs_gen.eval.benchmarks.toy_chain, cdgs_gen.toy;"
    "import cdgs_gen.testing, cdgs_gen.eval.functional, cdgs_gen.eval.viclip;"
    "from cdgs_gen.synthetic import DEMO_DIR;"
    "from cdgs_gen.testing import load_checkpoint_config; assert load_checkpoint_config('sd2_base')['unet'];"
    "missing = [str(p) for p in ('panorama/unet/config.json', 'panorama/unet/diffusion_pytorch_model.safetensors',"
    " 'panorama/tokenizer/tokenizer.json', 'video/transformer/diffusion_pytorch_model.safetensors',"
    " 'video/tokenizer/tokenizer.json') if not (DEMO_DIR / p).is_file()];"
    "assert not missing, missing;"
    "print(json.dumps({m.__name__: m.__file__ for m in (cdgs_gen, cdgs_gen.pipelines, cdgs_gen.eval)}))"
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
    out = subprocess.run([str(python), "-c", PROBE], check=True, cwd=tmp_path, capture_output=True, text=True)
    import json

    files = {k: Path(v) for k, v in json.loads(out.stdout).items()}
    if editable:
        assert files["cdgs_gen"] == src / "cdgs_gen" / "__init__.py"
        assert files["cdgs_gen.pipelines"] == src / "pipelines" / "__init__.py"
        assert files["cdgs_gen.eval"] == src / "eval" / "__init__.py"
    else:
        for name, path in files.items():
            assert env_dir in path.parents, (name, path)
            assert path.parent.name == name.split(".")[-1]
