"""The core knows tensors and callables: importing it loads no UNet, transformer or text encoder."""

import subprocess
import sys
from pathlib import Path

FORBIDDEN_MODULES = ("transformers", "diffusers.models.unets", "diffusers.models.transformers", "open_clip", "lpips")
CORE = Path(__file__).resolve().parents[1] / "cdgs_gen"


def test_importing_the_core_loads_no_model_code():
    code = (
        "import sys, cdgs_gen, cdgs_gen.toy;"
        f"bad = [m for m in sys.modules if m.startswith({FORBIDDEN_MODULES!r})];"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()
    assert out == ""


def test_core_sources_name_no_model_class():
    for path in list(CORE.glob("*.py")) + list(CORE.glob("toy/*.py")):
        text = path.read_text()
        for name in ("UNet2DConditionModel", "CogVideoXTransformer3DModel", "CLIPTextModel", "T5EncoderModel"):
            assert name not in text, (path, name)
