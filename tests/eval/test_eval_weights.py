"""Every weight a metric set needs, listed at once (``cdgs-eval weights``), and a run with missing weights refused in
one line naming all of them and ``--weights-dir``."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from cdgs_gen.eval import evaluate
from cdgs_gen.eval import weights as w


@pytest.fixture
def empty_machine(tmp_path, monkeypatch):
    """No torch hub checkpoints, an empty Hugging Face cache, no $CDGS_EVAL_WEIGHTS."""
    import huggingface_hub.constants

    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.delenv("CDGS_EVAL_WEIGHTS", raising=False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    return tmp_path


def test_the_listing_names_every_weight_with_its_source_command_and_where_it_looked(empty_machine, capsys):
    weights_dir = empty_machine / "weights"
    code = evaluate.main(["weights", "--weights-dir", str(weights_dir)])
    out = capsys.readouterr().out
    assert code == 1
    specs = {w.WEIGHTS[k] for m in evaluate.ALL_METRICS for k in w.METRIC_WEIGHTS[m]}
    assert len(specs) == len(w.WEIGHTS) == 10  # every weight the full metric set needs, each once
    for spec in specs:
        assert spec.name in out and spec.source in out
    assert out.count("MISSING") == 10 and "0 of 10 in place; 10 missing." in out
    assert f"looked in: {weights_dir / w.bb.RAFT_FILE}" in out
    assert f"curl -L -o {weights_dir}/{w.bb.RAFT_FILE} {w.bb.RAFT_URL}" in out
    assert f"--local-dir {weights_dir}/clip-vit-base-patch16" in out
    assert "open_clip.create_model_and_transforms('ViT-L-14', pretrained='openai')" in out


def test_weights_in_the_weights_dir_are_found(empty_machine, capsys):
    weights_dir = empty_machine / "weights"
    weights_dir.mkdir()
    (weights_dir / w.bb.RAFT_FILE).write_bytes(b"x")
    (weights_dir / "clip-vit-base-patch16").mkdir()
    assert (
        evaluate.main(["weights", "--metrics", "dynamic_degree", "clip_score", "--weights-dir", str(weights_dir)]) == 0
    )
    out = capsys.readouterr().out
    assert f"found: {weights_dir / w.bb.RAFT_FILE}" in out
    assert f"found: {weights_dir / 'clip-vit-base-patch16'}" in out
    assert "2 of 2 in place." in out
    assert w.bb.local_model_dir(w.bb.HF_CLIP_ID) == weights_dir / "clip-vit-base-patch16"


def test_a_run_with_missing_weights_names_all_of_them_in_one_line(empty_machine, capsys):
    folder = empty_machine / "runs"
    folder.mkdir()
    Image.fromarray(np.zeros((512, 1536, 3), np.uint8)).save(folder / "a.png")
    argv = [str(folder), "--metrics", "intra_lpips", "intra_style", "clip_score"]
    code = evaluate.main([*argv, "--weights-dir", str(empty_machine / "w")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0
    assert err.startswith("cdgs-eval: error: 3 weights missing:")
    for name in (w.bb.VGG16_FILE, w.bb.VGG19_FILE, w.bb.HF_CLIP_ID):
        assert name in err
    assert f"--weights-dir {empty_machine / 'w'}" in err and "`cdgs-eval weights --metrics" in err


def test_the_console_summary_under_random_weights_says_so(empty_machine, capsys):
    folder = empty_machine / "runs"
    folder.mkdir()
    Image.fromarray(np.zeros((64, 256, 3), np.uint8)).save(folder / "a.png")
    argv = [str(folder), "--metrics", "intra_lpips", "--crop", "64", "--stride", "64", "--allow-random-weights"]
    assert evaluate.main([*argv, "--out", str(empty_machine / "e")]) == 0
    out = capsys.readouterr().out
    assert "RANDOM backbone weights (--allow-random-weights): the numbers below mean nothing." in out
