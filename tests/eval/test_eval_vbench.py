"""VBench and SyncDiffusion parity of the newer metrics (imaging quality, overall consistency, Mean-CLIP-S through
torchmetrics), their loaders on random state dicts in the official files' key layouts, and the torchmetrics shape of
every metric class, one process and distributed."""

import argparse
import json
import math
import os
import socket
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from helpers import free_port
from PIL import Image
from torch import nn
from torchmetrics import Metric

from cdgs_gen.eval import (
    AestheticQuality,
    BackgroundConsistency,
    DynamicDegree,
    FrameCLIPScore,
    ImagingQuality,
    IntraLPIPS,
    IntraStyleLoss,
    OverallConsistency,
    PanoramaCLIPScore,
    SubjectConsistency,
    TemporalFlickering,
)
from cdgs_gen.eval import backbones as bb
from cdgs_gen.eval.functional.image import crop_stream, draw_crop
from cdgs_gen.eval.functional.video import (
    CLIP_MEAN,
    CLIP_STD,
    imaging_quality,
    middle_frame_indices,
    overall_consistency,
)
from cdgs_gen.eval.viclip import ViCLIP


class RecordingMusiq(nn.Module):
    """A MUSIQ stand-in: 100 x the mean of the [0, 1] frame it is given; records each input's shape and range."""

    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))
        self.calls = []

    def forward(self, frame):
        self.calls.append((tuple(frame.shape), float(frame.min()), float(frame.max())))
        return frame.mean() * 100


def test_imaging_quality_resizes_frames_as_vbench_and_divides_by_100():
    video = torch.randint(0, 256, (3, 3, 600, 1000), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    musiq = RecordingMusiq()
    metric = ImagingQuality(musiq, allow_random_weights=True)
    value = metric(video)
    # "longer" (VBench's default): scale 512 / 1000, each side int(scale * side): 600 -> 307, 1000 -> 512
    assert [c[0] for c in musiq.calls] == [(1, 3, 307, 512)] * 3  # one frame at a time
    assert all(0 <= low and high <= 1 for _, low, high in musiq.calls)
    frames = torch.nn.functional.interpolate(video.float(), size=(307, 512), mode="bilinear", antialias=False)
    expected = frames.round().clamp(0, 255).mean() / 255  # MUSIQ-scale mean / 100 on the stand-in
    assert float(value) == pytest.approx(float(expected), abs=2e-3)
    musiq.calls.clear()
    imaging_quality(video, musiq, mode="shorter")
    assert musiq.calls[0][0] == (1, 3, 512, 853)
    small = torch.randint(0, 256, (2, 3, 300, 400), dtype=torch.uint8)
    musiq.calls.clear()
    imaging_quality(small, musiq)
    assert musiq.calls[0][0] == (1, 3, 300, 400)  # a frame within 512 px is not resized
    with pytest.raises(ValueError, match="`mode` must be one of"):
        ImagingQuality(musiq, mode="square", allow_random_weights=True)


def test_musiq_loader_runs_pyiqa_on_a_spaq_layout_file(tmp_path, monkeypatch):
    from pyiqa.archs.musiq_arch import MUSIQ

    torch.manual_seed(0)
    reference = MUSIQ(pretrained=False).eval()
    torch.save(reference.state_dict(), tmp_path / bb.MUSIQ_FILE)
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path))
    model = bb.load_musiq()
    assert bb.is_pretrained(model)
    for name, value in reference.state_dict().items():
        assert torch.equal(model.state_dict()[name], value), name
    video = torch.randint(0, 256, (2, 3, 48, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        by_hand = [float(reference(frame[None].float() / 255)) for frame in video]
    metric = ImagingQuality(model)
    assert float(metric(video)) == pytest.approx(sum(by_hand) / 2 / 100, rel=1e-5)
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path / "empty"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    with pytest.raises(bb.MissingWeightsError, match="musiq_spaq_ckpt-358bb6af.pth") as info:
        bb.load_musiq()
    assert "IQA-PyTorch" in str(info.value)


def test_middle_sampling_is_vbench_get_frame_indices():
    # 49 frames, 8 intervals with edges int(linspace(0, 49, 9)) = 0 6 12 18 24 30 36 42 49: middles (a + b - 1) // 2
    assert middle_frame_indices(49) == [2, 8, 14, 20, 26, 32, 38, 45]
    assert middle_frame_indices(8) == list(range(8))
    assert middle_frame_indices(3) == [0, 1, 2, 2, 2, 2, 2, 2]  # shorter than 8: padded with the last


class RecordingViclip(nn.Module):
    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))
        self.frames = None

    def encode_vision(self, frames):
        self.frames = frames
        return frames.mean(dim=(1, 3, 4)) + 2.0

    def encode_text(self, texts):
        return torch.tensor([[1.0, 2.0, 0.5]])


def test_overall_consistency_is_the_cosine_on_eight_clip_transformed_frames():
    video = torch.zeros(49, 3, 32, 48, dtype=torch.uint8)
    for k in range(49):
        video[k] = k * 5  # frame k has the grey level 5k: the sampled frames are identifiable
    viclip = RecordingViclip()
    value = overall_consistency(video, "a fox", viclip)
    assert viclip.frames.shape == (1, 8, 3, 224, 224)  # shorter side 224, centre crop
    levels = viclip.frames[0, :, :, 100, 100] * torch.tensor(CLIP_STD) + torch.tensor(CLIP_MEAN)
    assert torch.allclose(levels[:, 0] * 255, torch.tensor([5.0 * k for k in middle_frame_indices(49)]), atol=0.01)
    feature = viclip.frames.mean(dim=(1, 3, 4)) + 2.0
    expected = torch.nn.functional.cosine_similarity(feature, torch.tensor([[1.0, 2.0, 0.5]]))
    assert float(value) == pytest.approx(float(expected), abs=1e-6)
    metric = OverallConsistency(viclip, allow_random_weights=True)
    metric.update(video, "a fox")
    assert float(metric.compute()) == pytest.approx(float(expected), abs=1e-6)


def _tiny_viclip():
    torch.manual_seed(0)
    return ViCLIP(
        num_frames=4,
        context_length=16,
        vision={"input_resolution": 28, "patch_size": 14, "width": 32, "layers": 2, "heads": 2, "output_dim": 16},
        text={"embed_dim": 16, "width": 32, "heads": 2, "layers": 2},
    ).eval()


def test_viclip_attends_jointly_over_space_and_time():
    """The class token sees every patch of every frame with no temporal order of its own: with a zero temporal
    embedding, reordering the frames leaves the video embedding unchanged; the temporal embedding breaks the tie."""
    model = _tiny_viclip()
    frames = torch.randn(1, 4, 3, 28, 28, generator=torch.Generator().manual_seed(1))
    reordered = frames[:, [2, 0, 3, 1]]
    with torch.no_grad():
        model.vision_encoder.temporal_positional_embedding.zero_()
        assert torch.allclose(model.encode_vision(frames), model.encode_vision(reordered), atol=1e-5)
        model.vision_encoder.temporal_positional_embedding.normal_()
        assert not torch.allclose(model.encode_vision(frames), model.encode_vision(reordered), atol=1e-3)
        # each frame's content matters
        changed = frames.clone()
        changed[:, 3] = 0
        assert not torch.allclose(model.encode_vision(frames), model.encode_vision(changed), atol=1e-3)


def test_viclip_text_is_causal_and_pools_the_end_token():
    model = _tiny_viclip()
    tokens = model.tokenizer(["a fox running"])
    end = int(tokens.argmax(dim=-1))
    assert int(tokens[0, end]) == 49407 and tokens.shape == (1, 16)
    garbage = tokens.clone()
    garbage[0, end + 1 :] = 400  # below the end token's id: tokens after it must not change the embedding
    with torch.no_grad():
        assert torch.allclose(model.text_encoder(tokens), model.text_encoder(garbage), atol=1e-6)
        other = tokens.clone()
        other[0, 1] = 500
        assert not torch.allclose(model.text_encoder(tokens), model.text_encoder(other), atol=1e-4)
    long = model.tokenizer(["word " * 40])
    assert int(long[0, -1]) == 49407  # truncated to the context with the end token kept last, as ViCLIP's tokenize


def test_viclip_has_the_official_layout_and_the_loader_reads_it(tmp_path, monkeypatch):
    """ViCLIP-L/14's keys and shapes as in ViClip-InternVid-10M-FLT.pth (its ``model`` entry), loaded strictly."""
    with torch.device("meta"):
        shapes = {k: tuple(v.shape) for k, v in ViCLIP().state_dict().items()}
    assert shapes["vision_encoder.conv1.weight"] == (1024, 3, 1, 14, 14)
    assert shapes["vision_encoder.temporal_positional_embedding"] == (1, 8, 1024)
    assert shapes["vision_encoder.positional_embedding"] == (257, 1024)
    assert shapes["vision_encoder.proj"] == (1024, 768)
    assert shapes["text_encoder.positional_embedding"] == (32, 768)
    assert shapes["text_encoder.text_projection"] == (768, 768)
    assert shapes["vision_encoder.transformer.resblocks.23.attn.in_proj_weight"] == (3072, 1024)
    assert shapes["text_encoder.transformer.resblocks.11.mlp.c_fc.weight"] == (3072, 768)
    assert "vision_encoder.transformer.resblocks.24.ln_1.weight" not in shapes and shapes["temp"] == ()
    assert sum(math.prod(s) for s in shapes.values()) == 427_590_145
    # the loader, on a random file in that layout (half precision, to keep the file small)
    torch.manual_seed(0)
    state = {k: torch.randn(s, dtype=torch.float16) for k, s in shapes.items()}
    # a training checkpoint: the weights under "model", beside a pickled config torch's safe loader refuses
    torch.save({"model": state, "config": argparse.Namespace(num_frames=8)}, tmp_path / bb.VICLIP_FILE)
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path))
    model = bb.load_viclip()
    assert bb.is_pretrained(model)
    assert torch.equal(model.state_dict()["vision_encoder.proj"], state["vision_encoder.proj"].float())
    assert torch.equal(
        model.state_dict()["text_encoder.token_embedding.weight"][7],
        state["text_encoder.token_embedding.weight"][7].float(),
    )


# --- Mean-CLIP-S through transformers and torchmetrics --------------------------------------------------------------


def _tiny_hf_clip(folder):
    from transformers import CLIPConfig, CLIPImageProcessor, CLIPModel, CLIPProcessor

    torch.manual_seed(0)
    model = CLIPModel(
        CLIPConfig(
            text_config={"hidden_size": 32, "intermediate_size": 64, "num_attention_heads": 2, "num_hidden_layers": 1},
            vision_config={
                "hidden_size": 32,
                "intermediate_size": 64,
                "num_attention_heads": 2,
                "num_hidden_layers": 1,
                "patch_size": 32,
                "image_size": 224,
            },
            projection_dim=16,
        )
    ).eval()
    processor = CLIPProcessor(
        image_processor=CLIPImageProcessor(), tokenizer=bb.open_clip_bpe_tokenizer(folder / "tok")
    )
    model.save_pretrained(folder / "clip")
    processor.save_pretrained(folder / "clip")
    return model, processor


def test_clip_tokenizer_built_offline_is_clips():
    import open_clip

    tokenizer = bb.open_clip_bpe_tokenizer(os.path.join(os.environ.get("TMPDIR", "/tmp"), "cdgs-clip-tok-test"))
    text = "A red fox, running through the snow!"
    assert tokenizer(text).input_ids == open_clip.tokenize([text])[0][: len(tokenizer(text).input_ids)].tolist()


def test_mean_clip_score_is_torchmetrics_clip_score_on_the_syncdiffusion_crop(tmp_path, monkeypatch):
    from torchmetrics.functional.multimodal import clip_score

    model, _ = _tiny_hf_clip(tmp_path)
    clip = bb.load_hf_clip(str(tmp_path / "clip"))
    assert bb.is_pretrained(clip)
    panorama = torch.rand(1, 3, 64, 256, generator=torch.Generator().manual_seed(0))
    metric = PanoramaCLIPScore(clip, crop=64, seed=2023)
    got = float(metric(panorama, ["a mountain range"]))
    # SyncDiffusion: np.random.seed(2023); left = np.random.randint(0, W - 512); the full-height crop
    left = np.random.RandomState(2023).randint(0, 256 - 64)
    crop = (panorama[0, :, :, left : left + 64] * 255).round().to(torch.int64)
    wrapped = bb.CLIPScoreModel(model, clip.processor)
    expected = float(clip_score(crop, "a mountain range", model_name_or_path=lambda: (wrapped, clip.processor)))
    assert got == pytest.approx(expected, abs=1e-4)
    # the score is the x100 cosine of transformers' projected embeddings, clamped at 0
    with torch.no_grad():
        inputs = clip.processor(text=["a mountain range"], images=[crop], return_tensors="pt", padding=True)
        out = model(**inputs)
    assert got == pytest.approx(max(100 * float((out.image_embeds * out.text_embeds).sum()), 0.0), abs=1e-3)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(bb.MissingWeightsError, match="openai/clip-vit-base-patch16"):
        bb.load_hf_clip(str(tmp_path / "nowhere"))


def test_crop_stream_is_syncdiffusions_numpy_stream():
    stream, legacy = crop_stream(2023), np.random.RandomState(2023)
    for width in (4608, 3072, 1024):
        assert draw_crop(stream, 512, width, 512) == (0, legacy.randint(0, width - 512))
    with pytest.raises(ValueError, match="wider than it"):
        draw_crop(crop_stream(), 512, 512, 512)


# --- the torchmetrics shape -----------------------------------------------------------------------------------------


class Features(nn.Module):
    def __init__(self):
        super().__init__()
        self.proj = nn.Linear(3, 4)
        self.drop = nn.Dropout(0.5)

    def forward(self, pixels):
        return self.drop(self.proj(pixels.mean(dim=(2, 3))))


class Lpips(nn.Module):
    def __init__(self):
        super().__init__()
        self.scale = nn.Parameter(torch.ones(1))
        self.drop = nn.Dropout(0.5)

    def forward(self, a, b):
        return self.drop(self.scale * (a - b).abs().mean(dim=(1, 2, 3))).view(-1, 1, 1, 1)


def _metrics():
    class Style(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(3, 2, 1)

        def forward(self, views):
            return [self.conv(views)]

    class Raft(nn.Module):
        def __init__(self):
            super().__init__()
            self.anchor = nn.Parameter(torch.zeros(1))

        def forward(self, a, b, num_flow_updates=12):
            return [torch.zeros(1, 2, *a.shape[-2:])]

    class Clip(nn.Module):
        image_size = 16

        def __init__(self):
            super().__init__()
            self.proj = nn.Linear(3, 3)

        def encode_image(self, images):
            return self.proj(images.mean(dim=(2, 3))) + 2

        def encode_normalized(self, pixels):
            return self.encode_image(pixels)

        def encode_text(self, texts):
            return torch.ones(len(texts), 3)

    ok = {"allow_random_weights": True}
    video = torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    panorama = torch.rand(1, 3, 8, 32, generator=torch.Generator().manual_seed(0))
    raft_sized = torch.randint(0, 256, (4, 3, 128, 128), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    return [
        (IntraLPIPS(Lpips(), crop=8, stride=8, **ok), (panorama * 2 - 1,)),
        (IntraStyleLoss(Style(), crop=8, stride=8, **ok), (panorama * 2 - 1,)),
        (PanoramaCLIPScore(Clip(), crop=8, views="all", **ok), (panorama, ["a lake"])),
        (TemporalFlickering(), (video,)),
        (SubjectConsistency(Features(), **ok), (video,)),
        (BackgroundConsistency(Clip(), **ok), (video,)),
        (DynamicDegree(Raft(), **ok), (raft_sized,)),
        (AestheticQuality(Clip(), nn.Linear(3, 1), **ok), (video,)),
        (ImagingQuality(RecordingMusiq(), **ok), (video,)),
        (OverallConsistency(RecordingViclip(), **ok), (video, "a fox")),
        (FrameCLIPScore(Clip(), **ok), (video, "a fox")),
    ]


def test_every_metric_is_a_torchmetrics_metric_with_summed_states_and_backbone_submodules():
    for metric, batch in _metrics():
        name = type(metric).__name__
        assert isinstance(metric, Metric), name
        assert metric._reductions.keys() == {"total", "weight"}, name
        assert metric.total.dtype == torch.float64, name
        assert metric.update(*batch) is None, name  # update returns nothing
        first, weight = metric.compute(), float(metric.weight)
        assert weight > 0, name
        value = metric(*batch)  # forward: this batch's value, and the batch is added to the state
        assert float(value) == pytest.approx(float(first), abs=1e-6), name
        assert float(metric.weight) == 2 * weight, name
        assert float(metric.compute()) == pytest.approx(float(first), abs=1e-6), name
        metric.reset()
        with pytest.warns(UserWarning, match="before the ``update``"):  # torchmetrics' warning, and NaN (0 / 0)
            assert math.isnan(float(metric.compute())), name
        modules = [m for m in metric.children() if any(True for _ in m.parameters())]
        if name != "TemporalFlickering":
            assert modules, f"{name}: its backbone is not a submodule"
            metric.to(torch.float64)  # .to() reaches the backbone
            assert all(p.dtype == torch.float64 for m in modules for p in m.parameters()), name
            metric.to(torch.float32)
            metric.train()
            assert not any(m.training for m in metric.modules() if m is not metric), f"{name}: a backbone trains"


def test_lpips_dropout_stays_off_when_the_metric_is_put_in_training_mode():
    panorama = torch.rand(1, 3, 8, 32, generator=torch.Generator().manual_seed(0)) * 2 - 1
    metric = IntraLPIPS(Lpips(), crop=8, stride=8, allow_random_weights=True).train()
    assert len({float(metric(panorama)) for _ in range(5)}) == 1


def _shard_worker(rank, world_size, port, videos, features_path, out):
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    features = Features().eval()
    features.load_state_dict(torch.load(features_path))
    metric = SubjectConsistency(features, allow_random_weights=True)
    for video in videos[rank::world_size]:
        metric.update(video)
    value = metric.compute()  # every process gets the reduced value
    torch.save(value, f"{out}.{rank}")
    dist.destroy_process_group()


@pytest.mark.slow  # several processes
def test_compute_reduces_the_states_over_processes(tmp_path):
    """Two gloo processes, each with part of the videos (of different lengths, so the frame-pair weighting matters),
    both compute the single-process value."""

    import torch.multiprocessing as mp

    torch.manual_seed(0)
    features = Features().eval()
    videos = [torch.randint(0, 256, (n, 3, 16, 16), dtype=torch.uint8) for n in (3, 9, 5, 2, 7)]
    single = SubjectConsistency(features, allow_random_weights=True)
    for video in videos:
        single.update(video)
    unweighted = float(
        torch.stack([SubjectConsistency(features, allow_random_weights=True)(v) for v in videos]).mean()
    )
    assert abs(float(single.compute()) - unweighted) > 1e-4  # the weighting is visible in this set
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    torch.save(features.state_dict(), tmp_path / "features.pt")
    out = tmp_path / "value"
    mp.spawn(_shard_worker, args=(2, port, videos, tmp_path / "features.pt", out), nprocs=2, join=True)
    for rank in range(2):
        assert float(torch.load(f"{out}.{rank}")) == pytest.approx(float(single.compute()), abs=1e-6)


def _eval_folder(root):
    rng = np.random.default_rng(0)
    for method in ("multidiffusion", "cdgs"):
        (root / method).mkdir(parents=True)
        for k in range(3):
            pixels = rng.integers(0, 255, (32, 96 + 32 * k, 3), dtype=np.uint8)
            Image.fromarray(pixels).save(root / method / f"p{k}.png")
            (root / method / f"p{k}.txt").write_text(f"a mountain range {k}")
        for k, frames in enumerate((5, 9)):
            iio.imwrite(root / method / f"v{k}.gif", rng.integers(0, 255, (frames, 16, 16, 3), dtype=np.uint8))


@pytest.mark.slow  # several processes
def test_cdgs_eval_under_accelerate_launch_gives_the_single_process_numbers(tmp_path):
    root = tmp_path / "runs"
    _eval_folder(root)
    common = [
        str(root),
        "--allow-random-weights",
        "--crop",
        "32",
        "--stride",
        "32",
        "--metrics",
        "intra_lpips",
        "clip_score",
        "temporal_flickering",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    from cdgs_gen.eval import evaluate

    assert evaluate.main([*common, "--out", str(tmp_path / "one")]) == 0  # one process: this one
    launched = subprocess.run(
        [
            sys.executable,
            "-m",
            "accelerate.commands.launch",
            "--multi_gpu",
            "--num_processes",
            "2",
            "--num_machines",
            "1",
            "--main_process_port",
            str(free_port()),  # not the default 29500, which another job on the machine may hold
            "--mixed_precision",
            "no",
            "--dynamo_backend",
            "no",
            "-m",
            "cdgs_gen.eval.evaluate",
            *common,
            "--out",
            str(tmp_path / "two"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    # the processes' own errors come before the launcher's traceback: show those, without the progress bars
    own = [line for line in launched.stderr.splitlines() if not line.startswith("cdgs-eval:")]
    assert launched.returncode == 0, "\n".join(own)[:4000]
    one = json.loads((tmp_path / "one" / "results.json").read_text())
    two = json.loads((tmp_path / "two" / "results.json").read_text())
    assert [r["file"] for r in one["files"]] == [r["file"] for r in two["files"]]
    for a, b in zip(one["files"], two["files"]):
        for key in ("intra_lpips", "clip_score", "temporal_flickering"):
            if key in a:
                assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-6), (a["file"], key)
    for method, stats in one["summary"]["by_method"].items():
        for key, s in stats.items():
            assert two["summary"]["by_method"][method][key]["mean"] == pytest.approx(s["mean"], rel=1e-5, abs=1e-6)
            assert two["summary"]["by_method"][method][key]["n"] == s["n"]
    assert one["summary"]["by_method"]["cdgs"]["temporal_flickering"]["n"] == 2


def test_protocol_script_writes_the_fixed_inputs_and_prints_the_table(tmp_path, capsys):
    from cdgs_gen.eval import protocol

    assert protocol.main(["--allow-random-weights", "--metrics", "temporal_flickering", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "RANDOM" in printed and "| temporal_flickering | VBench" in printed and "vbench evaluate" in printed
    inputs = tmp_path / "inputs"
    assert Image.open(inputs / "panorama" / "one_scene.png").size == (2048, 512)
    video = iio.imread(inputs / "video" / "pan.mp4")
    assert video.shape == (49, 480, 720, 3)
    assert json.loads((inputs / "video" / "prompts.json").read_text())["pan.mp4"] == protocol.PROMPT
    values = json.loads((tmp_path / "protocol.json").read_text())["values"]["temporal_flickering"]
    # no backbone in this metric, so the values are real: a still video does not flicker, a slow pan barely,
    # hard cuts and brightness flicker more
    assert values["still"] == pytest.approx(1.0, abs=1e-3)
    assert values["still"] > values["pan"] > values["cuts"] > values["flicker"]
    assert set(values) == {"still", "pan", "cuts", "flicker"}


def test_every_metric_class_has_the_functional_form_of_the_same_name():
    import re

    import cdgs_gen.eval as metrics
    import cdgs_gen.eval.functional as functional

    for name in metrics.__all__:
        snake = re.sub(r"(?<=[a-z])(?=[A-Z])|(?<=[A-Z])(?=[A-Z][a-z])", "_", name).lower()
        assert callable(getattr(functional, snake, None)), f"{name} has no cdgs_gen.eval.functional.{snake}"
        assert issubclass(getattr(metrics, name), Metric)


def _clip_shard_worker(rank, world_size, port, panoramas, clip_dir, out, sync, batches=None):
    from datetime import timedelta

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    # a collective that one process never joins fails here in a minute instead of gloo's 30
    dist.init_process_group("gloo", rank=rank, world_size=world_size, timeout=timedelta(seconds=60))
    metric = PanoramaCLIPScore(bb.load_hf_clip(clip_dir), crop=32, seed=2023, sync_crops=sync)
    share = panoramas[rank::world_size]  # round robin
    sizes = (batches or {}).get(rank, [1] * len(share))  # panoramas per update (one by default)
    start = 0
    for n in sizes:
        metric.update(torch.cat([p for p, _ in share[start : start + n]]), [t for _, t in share[start : start + n]])
        start += n
    torch.save(metric.compute(), f"{out}.{rank}")
    dist.destroy_process_group()


@pytest.mark.slow  # several processes
def test_panorama_clip_score_in_a_process_group_is_the_one_process_value_without_skips(tmp_path):
    """Two gloo processes, each updating with its round-robin share of panoramas of different widths: the random
    views are those one process draws (the metric gathers the other processes' sizes), so compute() is the
    one-process value; without the gathering (sync_crops=False, no skip() calls) it is not."""

    import torch.multiprocessing as mp

    _tiny_hf_clip(tmp_path)
    clip = bb.load_hf_clip(str(tmp_path / "clip"))
    gen = torch.Generator().manual_seed(3)
    panoramas = [(torch.rand(1, 3, 32, 64 + 40 * k, generator=gen), f"a landscape {k}") for k in range(4)]
    single = PanoramaCLIPScore(clip, crop=32, seed=2023)
    for panorama, text in panoramas:
        single.update(panorama, [text])
    expected = float(single.compute())
    values = {}
    for sync in (True, False):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        out = tmp_path / f"value-{sync}"
        mp.spawn(
            _clip_shard_worker,
            args=(2, port, panoramas, str(tmp_path / "clip"), out, sync),
            nprocs=2,
            join=True,
        )
        values[sync] = [float(torch.load(f"{out}.{rank}")) for rank in range(2)]
    assert values[True] == [pytest.approx(expected, abs=1e-5)] * 2
    assert abs(values[False][0] - expected) > 1e-4  # the naive split draws other views


@pytest.mark.slow  # several processes
def test_panorama_clip_score_with_a_different_number_of_updates_per_process_neither_blocks_nor_changes(tmp_path):
    """Five panoramas over two processes: process 0 updates three times, process 1 once with a batch of two. Nothing
    is exchanged in update() (torchmetrics' rule: states meet at compute()), so the uneven counts cannot block, and
    compute() is still the one-process value."""
    import torch.multiprocessing as mp

    _tiny_hf_clip(tmp_path)
    clip = bb.load_hf_clip(str(tmp_path / "clip"))
    gen = torch.Generator().manual_seed(4)
    panoramas = [(torch.rand(1, 3, 32, 96, generator=gen), f"a coast {k}") for k in range(5)]
    single = PanoramaCLIPScore(clip, crop=32, seed=2023)
    for panorama, text in panoramas:
        single.update(panorama, [text])
    expected = float(single.compute())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "uneven"
    batches = {0: [1, 1, 1], 1: [2]}
    mp.spawn(
        _clip_shard_worker, args=(2, port, panoramas, str(tmp_path / "clip"), out, True, batches), nprocs=2, join=True
    )
    assert [float(torch.load(f"{out}.{rank}")) for rank in range(2)] == [pytest.approx(expected, abs=1e-5)] * 2
