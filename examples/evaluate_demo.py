"""Generate a few demo panoramas and videos with the CLI's machinery, then evaluate them with cdgs-eval.

The metric backbones need real weights (VGG, CLIP, DINO; see cdgs_gen.eval.backbones). Without them only the
model-free metric runs here (temporal flickering); pass --all with the weights in $CDGS_EVAL_WEIGHTS for the rest.
"""

import sys
from pathlib import Path

from cdgs_gen.apps import cli
from cdgs_gen.eval.evaluate import main as evaluate

out = Path("runs/example_eval")
for kind, prompts in (("panorama", "prompts/demo_panorama.txt"), ("video", "prompts/demo_video.jsonl")):
    for method in ("multidiffusion", "cdgs"):
        cli.main(
            [
                kind,
                "--prompts",
                prompts,
                "--out",
                str(out / kind / method),
                "--method",
                method,
                "--steps",
                "20",
                "--device",
                "cpu",
            ]
        )
metrics = [] if "--all" in sys.argv else ["--metrics", "temporal_flickering"]
sys.exit(evaluate([str(out / "video"), *metrics]))
