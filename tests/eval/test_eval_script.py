import json

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from PIL import Image
from torch import nn

from cdgs_gen.eval import backbones as bb
from cdgs_gen.eval.evaluate import EvalSettings, discover, evaluate_folder, main


class MeanDistance(nn.Module):
    def forward(self, a, b):
        return (a.mean(dim=(1, 2, 3)) - b.mean(dim=(1, 2, 3))).abs().view(-1, 1, 1, 1)


class HashClip:
    """Image embedding: mean RGB; text embedding: a fixed vector per prompt (deterministic)."""

    image_size = 8

    def encode_image(self, images):
        return images.mean(dim=(2, 3))

    encode_normalized = encode_image

    def encode_text(self, texts):
        return torch.stack([torch.tensor([1.0, 0.5, float(len(t) % 3)]) for t in texts])


class StillRaft(nn.Module):
    """Zero flow: every video is still (dynamic degree 0)."""

    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))

    def forward(self, a, b, num_flow_updates=12):
        return [torch.zeros(a.shape[0], 2, *a.shape[-2:])]


class MeanPool(nn.Module):
    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(3, 4)

    def forward(self, pixels):
        return self.proj(pixels.mean(dim=(2, 3)))


class MeanMusiq(nn.Module):
    """A MUSIQ stand-in: 100 x the frame's mean pixel (VBench hands MUSIQ [0, 1] frames)."""

    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))

    def forward(self, frame):
        return frame.mean() * 100


class MeanViclip(nn.Module):
    """A ViCLIP stand-in: the video feature is the mean colour of the sampled frames, the text one fixed."""

    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))

    def encode_vision(self, frames):
        return frames.mean(dim=(1, 3, 4)) + 3.0

    def encode_text(self, texts):
        return torch.tensor([[1.0, 0.5, 0.25]] * len(texts))


def _folder(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "runs"
    for method in ("multidiffusion", "cdgs"):
        (root / method).mkdir(parents=True)
        for k in range(2):
            pixels = rng.integers(0, 255, (8, 32, 3), dtype=np.uint8)
            if method == "cdgs":
                pixels[:] = pixels[:, :8].mean(axis=(0, 1)).astype(np.uint8)  # coherent: one colour everywhere
            Image.fromarray(pixels).save(root / method / f"pano_{k}.png")
            (root / method / f"pano_{k}.txt").write_text("a mountain range")
        video = rng.integers(0, 255, (5, 128, 128, 3), dtype=np.uint8)
        iio.imwrite(root / method / "clip_0.gif", video)
        (root / method / "clip_0.txt").write_text("a fox running")
    return root


def _backbones():
    torch.manual_seed(0)
    conv = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.ReLU(), nn.Conv2d(4, 4, 3, padding=1))
    return {
        "lpips": MeanDistance(),
        "style": bb.StyleFeatures(conv, layers=(0, 2)),
        "clip": HashClip(),
        "clip_l14": HashClip(),
        "clip_b32": HashClip(),
        "raft": StillRaft(),
        "aesthetic_head": nn.Linear(3, 1),
        "dino": MeanPool(),
        "musiq": MeanMusiq(),
        "viclip": MeanViclip(),
    }


def test_script_runs_end_to_end_and_writes_every_output(tmp_path):
    root = _folder(tmp_path)
    out = tmp_path / "report"
    settings = EvalSettings(crop=8, stride=8, allow_random_weights=True)
    result = evaluate_folder(root, out, backbones=_backbones(), settings=settings)
    names = {p.split("/")[-1] for p in result["written"]}
    assert {"results.json", "results.csv", "results.md", "strip.png"} <= names
    assert {
        f"fig_{m}.png"
        for m in (
            "intra_lpips",
            "intra_style",
            "clip_score",
            "subject_consistency",
            "background_consistency",
            "temporal_flickering",
            "dynamic_degree",
            "aesthetic",
            "imaging_quality",
            "overall_consistency",
            "frame_clip_score",
        )
    } <= names
    payload = json.loads((out / "results.json").read_text())
    assert "RANDOM" in payload["notes"]["WARNING"]
    summary = payload["summary"]["by_method"]
    assert summary["cdgs"]["intra_lpips"]["n"] == 2 and summary["multidiffusion"]["temporal_flickering"]["n"] == 1
    # the one-colour "cdgs" panoramas have identical views: zero LPIPS and zero style loss
    assert summary["cdgs"]["intra_lpips"]["mean"] == pytest.approx(0.0, abs=1e-6)
    assert summary["cdgs"]["intra_style"]["mean"] == pytest.approx(0.0, abs=1e-9)
    assert summary["multidiffusion"]["intra_lpips"]["mean"] > 0
    table = (out / "results.md").read_text()
    assert "| cdgs |" in table and "Intra-LPIPS" in table and "sum over view pairs" in table
    csv_lines = (out / "results.csv").read_text().splitlines()
    assert len(csv_lines) == 1 + 6
    for png in out.glob("*.png"):
        assert png.read_bytes()[:4] == b"\x89PNG"


def test_manifest_is_read_and_paths_outside_are_refused(tmp_path):
    root = _folder(tmp_path)
    lines = [{"file": "cdgs/pano_0.png", "prompt": "a lake", "method": "cdgs-b10"}]
    (root / "manifest.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    items = discover(root)
    assert [(i.method, i.prompt, i.kind) for i in items] == [("cdgs-b10", "a lake", "panorama")]
    (root / "manifest.jsonl").write_text(json.dumps({"file": "../../etc/passwd"}) + "\n")
    with pytest.raises(ValueError, match="manifest.jsonl:1"):
        discover(root)


def test_cli_without_weights_exits_2_with_the_missing_file(tmp_path, monkeypatch, capsys):
    root = _folder(tmp_path)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    code = main(
        [
            str(root),
            "--metrics",
            "intra_lpips",
            "--crop",
            "8",
            "--stride",
            "8",
            "--weights-dir",
            str(tmp_path / "empty"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "vgg16-397923af.pth" in err and "download.pytorch.org" in err


def test_cli_rejects_a_missing_folder(tmp_path, capsys):
    assert main([str(tmp_path / "nope"), "--metrics", "temporal_flickering"]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_cli_temporal_flickering_needs_no_model(tmp_path, capsys):
    root = _folder(tmp_path)
    assert main([str(root), "--metrics", "temporal_flickering", "--out", str(tmp_path / "o")]) == 0
    payload = json.loads((tmp_path / "o" / "results.json").read_text())
    values = [r["temporal_flickering"] for r in payload["files"] if "temporal_flickering" in r]
    assert len(values) == 2 and all(0 < v < 1 for v in values)


def _demo_sized(tmp_path, width=512):
    """Two 64-px-high panoramas, the bundled demo's size (cdgs-gen panorama on the demo model writes 64 x 512)."""
    rng = np.random.default_rng(1)
    root = tmp_path / "demo" / "cdgs"
    root.mkdir(parents=True)
    for k in range(2):
        Image.fromarray(rng.integers(0, 255, (64, width, 3), dtype=np.uint8)).save(root / f"p{k}.png")
        (root / f"p{k}.txt").write_text("a sky")
    return root.parent


def test_the_default_views_are_as_high_as_the_panoramas_so_the_demos_output_is_scored(tmp_path):
    """The protocol's crop is the panorama's height (SyncDiffusion: 512 on 512-px panoramas): on the demo's 64 x 512
    panoramas the default views are 64 px at stride 64, i.e. 8 views a panorama and 28 pairs."""
    settings = EvalSettings(metrics=("intra_lpips", "intra_style", "clip_score"), allow_random_weights=True)
    result = evaluate_folder(_demo_sized(tmp_path), tmp_path / "o", backbones=_backbones(), settings=settings)
    written = json.loads((tmp_path / "o" / "results.json").read_text())["settings"]
    assert (written["crop"], written["stride"]) == (64, 64)
    assert sorted(r["file"].split("/")[-1] for r in result["rows"]) == ["p0.png", "p1.png"]
    assert all(np.isfinite(r["intra_lpips"]) and r["intra_lpips"] > 0 for r in result["rows"])
    # the same numbers as asking for those views explicitly
    explicit = EvalSettings(metrics=("intra_lpips",), crop=64, stride=64, allow_random_weights=True)
    again = evaluate_folder(_demo_sized(tmp_path / "b"), tmp_path / "o2", backbones=_backbones(), settings=explicit)
    assert [r["intra_lpips"] for r in again["rows"]] == [r["intra_lpips"] for r in result["rows"]]


@pytest.mark.parametrize(
    ("flags", "broken"),
    [
        (["--crop", "512"], ["clip_score", "intra_lpips", "intra_style"]),  # every view metric, in one message
        (["--crop", "64", "--stride", "600"], ["intra_lpips", "intra_style"]),
    ],
)
def test_a_view_size_that_cannot_fit_is_one_message_naming_every_metric_it_breaks(tmp_path, capsys, flags, broken):
    code = main([str(_demo_sized(tmp_path)), *flags, "--allow-random-weights"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "a 64x512 px panorama cannot take " + " ".join(flags) in err
    for metric in ("clip_score", "intra_lpips", "intra_style"):
        assert (metric in err) == (metric in broken), err
    assert "leave --crop / --stride out (views as high as the panorama, 64 px)" in err


def test_a_panorama_too_narrow_for_views_of_its_height_gets_views_that_fit(tmp_path, capsys):
    """64 x 96: one 64-px view at stride 64, so the pair metric needs smaller views, and the message gives some."""
    code = main([str(_demo_sized(tmp_path, width=96)), "--metrics", "intra_lpips", "--allow-random-weights"])
    err = capsys.readouterr().err
    assert code == 2
    assert "a 64x96 px panorama cannot take views as high as the panorama (64 px, stride 64)" in err, err
    assert "pass views that fit, e.g. --crop 64 --stride 32" in err, err


def test_the_help_is_plain_text_and_names_the_weights_subcommand(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "``" not in text and ":mod:" not in text
    assert "cdgs-eval weights" in text and "as high as the panoramas" in text


def test_the_get_it_commands_name_a_real_folder_without_the_environment_variable(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv(bb.WEIGHTS_ENV, raising=False)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    assert main(["weights", "--metrics", "intra_lpips", "clip_score"]) == 1
    commands = [line for line in capsys.readouterr().out.splitlines() if "get it:" in line]
    assert len(commands) == 2 and not any("$" in line for line in commands)
    checkpoints = str(tmp_path / "torch" / "hub" / "checkpoints")
    assert f"curl -L -o {checkpoints}/vgg16-397923af.pth" in commands[0]
    assert commands[1].endswith("huggingface-cli download openai/clip-vit-base-patch16")
