import itertools
import math

import numpy as np
import pytest
import torch
from torch import nn

from cdgs_gen.eval import IntraLPIPS, IntraStyleLoss, PanoramaCLIPScore, SubjectConsistency, TemporalFlickering
from cdgs_gen.eval import backbones as bb
from cdgs_gen.eval.functional.image import (
    clip_score,
    crop_starts,
    gram_matrix,
    intra_lpips,
    intra_style_loss,
    panorama_clip_score,
    view_crops,
)
from cdgs_gen.eval.functional.video import (
    consistency_from_features,
    subject_consistency,
    temporal_flickering,
)


class MeanDistance(nn.Module):
    """A stand-in LPIPS: |mean(a) - mean(b)| per pair, so every pair's value is known."""

    def forward(self, a, b):
        return (a.mean(dim=(1, 2, 3)) - b.mean(dim=(1, 2, 3))).abs().view(-1, 1, 1, 1)


def _panorama(levels, crop=8):
    """Views of constant value: levels[k] in [-1, 1] for the k-th crop-wide block."""
    return torch.cat([torch.full((1, 3, crop, crop), float(v)) for v in levels], dim=-1)


# --- temporal flickering ------------------------------------------------------------------------------------


def test_temporal_flickering_of_a_still_video_is_one():
    video = torch.full((6, 3, 4, 4), 117, dtype=torch.uint8)
    assert temporal_flickering(video).item() == 1.0


def test_temporal_flickering_of_known_pixel_steps():
    frames = torch.zeros(5, 3, 4, 4, dtype=torch.uint8)
    frames[1::2] = 10  # 0, 10, 0, 10, 0: every step moves every pixel by 10
    assert temporal_flickering(frames).item() == pytest.approx((255 - 10) / 255)
    half = frames.clone()
    half[1::2, :, :2] = 0  # only half the pixels move
    assert temporal_flickering(half).item() == pytest.approx((255 - 5) / 255)
    # float [0, 1] frames give the same number
    assert temporal_flickering(frames.float() / 255).item() == pytest.approx((255 - 10) / 255)


def test_video_checks_name_shape_and_range():
    with pytest.raises(ValueError, match=r"\(F >= 2, 3, H, W\)"):
        temporal_flickering(torch.zeros(1, 3, 4, 4))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        temporal_flickering(torch.full((3, 3, 4, 4), 2.0))
    metric = TemporalFlickering()
    metric.update(torch.zeros(3, 3, 2, 2, dtype=torch.uint8))
    assert metric.compute().item() == 1.0


# --- subject consistency -----------------------------------------------------------------------------------


def test_consistency_formula_on_features_with_known_cosines():
    a = math.pi / 3
    feats = torch.tensor([[1.0, 0.0], [math.cos(a), math.sin(a)], [-1.0, 0.0]])
    # i=1: cos(f1,f0)=0.5, cos(f1,f0)=0.5 -> 0.5 ; i=2: cos(f2,f1)=-0.5 -> 0, cos(f2,f0)=-1 -> 0 -> 0
    assert consistency_from_features(feats).item() == pytest.approx((0.5 + 0.0) / 2)
    assert consistency_from_features(torch.ones(4, 3)).item() == pytest.approx(1.0)


def test_subject_consistency_on_a_fixed_random_vit():
    from transformers import ViTConfig, ViTModel

    torch.manual_seed(0)
    vit = ViTModel(
        ViTConfig(
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            image_size=32,
            patch_size=16,
        ),
        add_pooling_layer=False,
    ).eval()
    dino = bb.ViTCLSFeatures(vit)
    still = torch.randint(0, 255, (1, 3, 40, 60), dtype=torch.uint8).expand(4, -1, -1, -1).clone()
    assert subject_consistency(still, dino).item() == pytest.approx(1.0, abs=1e-5)
    changing = torch.randint(0, 255, (4, 3, 40, 60), dtype=torch.uint8)
    from cdgs_gen.eval.functional.video import dino_preprocess

    with torch.no_grad():
        expected = consistency_from_features(dino(dino_preprocess(changing)))
    assert dino_preprocess(changing).shape[-2:] == (224, 336)  # shorter side 224, no crop
    metric = SubjectConsistency(dino, allow_random_weights=True)
    metric.update(changing)
    assert metric.compute().item() == pytest.approx(expected.item(), abs=1e-6)
    assert metric.compute().item() < 1.0


# --- Intra-LPIPS and crops ----------------------------------------------------------------------------------


@pytest.mark.parametrize("width,views", [(512, 1), (1024, 2), (4608, 9), (4700, 9)])
def test_view_enumeration_is_non_overlapping_and_complete(width, views):
    starts = crop_starts(width, 512, 512)
    assert len(starts) == views and starts == [512 * k for k in range(views)]


def test_intra_lpips_is_the_mean_over_all_view_pairs():
    levels = [-1.0, 0.0, 0.5, 1.0]
    pano = _panorama(levels)
    got = intra_lpips(pano, MeanDistance(), crop=8, stride=8)
    pairs = list(itertools.combinations(levels, 2))
    assert len(pairs) == 6
    assert got.item() == pytest.approx(sum(abs(a - b) for a, b in pairs) / 6)
    metric = IntraLPIPS(MeanDistance(), crop=8, stride=8, allow_random_weights=True)
    assert metric(torch.cat([pano, _panorama([0.0, 0.0, 0.0, 0.0])])).item() == pytest.approx(got.item() / 2)
    assert metric.last_values.tolist() == pytest.approx([got.item(), 0.0])
    assert metric(pano).item() == pytest.approx(got.item())  # forward: this batch's value
    assert metric.compute().item() == pytest.approx(2 * got.item() / 3)  # compute: all three panoramas


def test_image_range_is_checked():
    with pytest.raises(ValueError, match=r"\[-1.0, 1.0\]"):
        intra_lpips(torch.full((1, 3, 8, 16), 3.0), MeanDistance(), crop=8, stride=8)
    with pytest.raises(ValueError, match=r"\(N, 3, H, W\)"):
        intra_lpips(torch.zeros(3, 8, 16), MeanDistance(), crop=8, stride=8)
    with pytest.raises(ValueError, match="one 8-px view"):
        intra_lpips(torch.zeros(1, 3, 8, 8), MeanDistance(), crop=8, stride=8)


# --- style loss ------------------------------------------------------------------------------------------------


def _tiny_vgg():
    torch.manual_seed(3)
    net = nn.Sequential(
        nn.Conv2d(3, 4, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(4, 5, 3, padding=1), nn.ReLU(inplace=True)
    )
    for p in net.parameters():
        nn.init.uniform_(p, -0.5, 0.5)
    return bb.StyleFeatures(net, layers=(0, 2)).eval()


def test_gram_is_normalised_by_c_h_w():
    f = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(1, 2, 3, 4)
    flat = f.reshape(2, 12)
    assert torch.allclose(gram_matrix(f)[0], flat @ flat.T / (2 * 3 * 4))


def test_style_loss_matches_a_direct_computation_sum_and_mean():
    feats = _tiny_vgg()
    torch.manual_seed(0)
    pano = torch.rand(1, 3, 8, 24) * 2 - 1  # three 8-px views
    views = view_crops(pano[0], 8, 8)
    direct = []
    with torch.no_grad():
        for i, j in itertools.combinations(range(3), 2):
            loss = 0.0
            for layer in (0, 2):
                x_i, x_j = views[i : i + 1], views[j : j + 1]
                # pre-ReLU activations of the same conv layers, computed by hand
                mean = torch.tensor(feats.mean).view(1, 3, 1, 1)
                std = torch.tensor(feats.std).view(1, 3, 1, 1)
                a, b = ((x_i + 1) / 2 - mean) / std, ((x_j + 1) / 2 - mean) / std
                a0, b0 = feats.features[0](a), feats.features[0](b)
                if layer == 2:
                    a0 = feats.features[2](torch.relu(a0))
                    b0 = feats.features[2](torch.relu(b0))
                c, h, w = a0.shape[1:]
                ga = a0.reshape(c, -1) @ a0.reshape(c, -1).T / (c * h * w)
                gb = b0.reshape(c, -1) @ b0.reshape(c, -1).T / (c * h * w)
                loss += ((ga - gb) ** 2).mean().item()
            direct.append(loss)
    summed = intra_style_loss(pano, feats, crop=8, stride=8, aggregation="sum").item()
    mean = intra_style_loss(pano, feats, crop=8, stride=8, aggregation="mean").item()
    assert summed == pytest.approx(sum(direct), rel=1e-5)
    assert mean == pytest.approx(sum(direct) / 3, rel=1e-5)
    with pytest.raises(ValueError, match="aggregation"):
        IntraStyleLoss(feats, aggregation="median", allow_random_weights=True)


# --- CLIP score ----------------------------------------------------------------------------------------------


class FakeClip:
    """Image embedding = (mean red, mean green); text embedding looked up: known cosines."""

    def __init__(self, texts):
        self.texts = texts

    def encode_image(self, images):
        return images[:, :2].mean(dim=(2, 3))

    def encode_text(self, texts):
        return torch.stack([self.texts[t] for t in texts])


def test_clip_score_is_100_cosine_clamped_at_zero():
    clip = FakeClip(
        {"red": torch.tensor([1.0, 0.0]), "diag": torch.tensor([1.0, 1.0]), "anti": torch.tensor([-1.0, 0.0])}
    )
    red = torch.zeros(1, 3, 4, 4)
    red[:, 0] = 1.0
    assert clip_score(red, ["red"], clip).item() == pytest.approx(100.0)
    assert clip_score(red, ["diag"], clip).item() == pytest.approx(100 / math.sqrt(2))
    assert clip_score(red, ["anti"], clip).item() == 0.0  # cosine -1 clamps to 0
    assert clip_score((red * 255).to(torch.uint8), ["red"], clip).item() == pytest.approx(100.0)


def test_panorama_clip_score_random_view_is_seeded_and_all_views_average():
    clip = FakeClip({"red": torch.tensor([1.0, 0.0])})
    pano = torch.zeros(1, 3, 8, 16)
    pano[:, 0, :, :8] = 1.0  # left view red, right view green
    pano[:, 1, :, 8:] = 1.0
    all_views = panorama_clip_score(pano, ["red"], clip, crop=8, views="all")
    assert all_views.item() == pytest.approx(50.0)
    a = panorama_clip_score(pano, ["red"], clip, crop=8, seed=2023)
    b = panorama_clip_score(pano, ["red"], clip, crop=8, seed=2023)
    assert torch.equal(a, b)
    metric = PanoramaCLIPScore(clip, crop=8, allow_random_weights=True)
    one_by_one = torch.stack([metric(pano, ["red"]) for _ in range(3)])
    batched = PanoramaCLIPScore(clip, crop=8, allow_random_weights=True)
    batched.update(torch.cat([pano, pano, pano]), ["red"] * 3)
    assert torch.allclose(one_by_one, batched.last_values)  # same crops however batched
    assert len(set(one_by_one.tolist())) > 1  # the crops move: a random view each time
    # a process that skips a panorama stays on the stream: its next crop is the single-process third one
    skipping = PanoramaCLIPScore(clip, crop=8, allow_random_weights=True)
    skipping.skip(8, 16)
    skipping.skip(8, 16)
    assert torch.allclose(skipping(pano, ["red"]), one_by_one[2])


# --- offline behaviour -----------------------------------------------------------------------------------------


def test_missing_weight_file_says_which_where_and_from_where(tmp_path, monkeypatch):
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path / "weights"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    with pytest.raises(bb.MissingWeightsError) as info:
        bb.load_vgg19_style()
    message = str(info.value)
    assert bb.VGG19_FILE in message and bb.VGG19_URL in message and "CDGS_EVAL_WEIGHTS" in message
    with pytest.raises(bb.MissingWeightsError, match="sa_0_4_vit_l_14_linear.pth"):
        bb.load_aesthetic_head()
    with pytest.raises(bb.MissingWeightsError, match="facebook/dino-vitb16"):
        bb.load_dino(str(tmp_path / "no-such-dir"))


def test_untagged_backbones_are_refused_unless_random_weights_are_allowed():
    with pytest.raises(ValueError, match="allow_random_weights"):
        IntraLPIPS(MeanDistance())
    IntraLPIPS(MeanDistance(), allow_random_weights=True)
    IntraLPIPS(bb.mark_pretrained(MeanDistance()))  # tagged: accepted
    IntraLPIPS(lambda: bb.mark_pretrained(MeanDistance()))  # a zero-argument factory


def test_lpips_vgg_loader_maps_torchvision_vgg16_weights(tmp_path):
    from torchvision.models import vgg16

    torch.manual_seed(0)
    reference = vgg16()
    path = tmp_path / bb.VGG16_FILE
    torch.save(reference.state_dict(), path)
    net = bb.load_lpips_vgg(str(path))
    assert bb.is_pretrained(net)
    assert torch.equal(net.net.slice1[0].weight, reference.features[0].weight)
    assert torch.equal(getattr(net.net.slice5, "28").bias, reference.features[28].bias)


def test_dino_preprocess_is_vbench_resize_with_torchvision_truncation():
    """VBench resizes the shorter side to 224 with torchvision (bilinear, no antialias): 854x480 -> 398 px wide
    (torchvision truncates 398.53; rounding gave 399)."""
    from cdgs_gen.eval.functional.video import dino_preprocess

    video = torch.randint(0, 256, (2, 3, 480, 854), dtype=torch.uint8)
    out = dino_preprocess(video)
    assert out.shape == (2, 3, 224, 398)
    # a flat frame stays flat: (v / 255 - mean) / std per channel
    flat = torch.full((2, 3, 480, 854), 200, dtype=torch.uint8)
    expected = (200 / 255 - torch.tensor([0.485, 0.456, 0.406])) / torch.tensor([0.229, 0.224, 0.225])
    assert torch.allclose(dino_preprocess(flat)[0, :, 100, 100], expected, atol=1e-5)


def test_clip_preprocess_centre_crops_instead_of_squashing():
    """VBench's clip_transform: shorter side to 224 (480 x 720 -> 224 x 336), then the centre 224 x 224, i.e. original
    columns 120..600. A frame white on columns 100..620 and black outside is all white after it (a squash of the whole
    frame would keep the black edges)."""
    from cdgs_gen.eval.functional.video import CLIP_MEAN, CLIP_STD, clip_preprocess

    video = torch.zeros(2, 3, 480, 720, dtype=torch.uint8)
    video[..., 100:620] = 255
    out = clip_preprocess(video)
    assert out.shape == (2, 3, 224, 224)
    white = (1 - torch.tensor(CLIP_MEAN)) / torch.tensor(CLIP_STD)
    assert torch.allclose(out[0, :, :, 10:-10].mean(dim=(1, 2)), white, atol=1e-4)
    squashed = torch.nn.functional.interpolate(video.float(), size=(224, 224), mode="bicubic") / 255
    assert float(squashed[0, 0, :, :10].mean()) < 0.1  # the square resize keeps the black left edge


def test_an_openai_layout_clip_file_builds_quickgelu(tmp_path, monkeypatch):
    """OpenAI CLIP weights were trained with QuickGELU: a checkpoint loaded from a file must build it (open_clip builds
    plain GELU for a file path unless forced)."""
    import open_clip
    from open_clip.transformer import QuickGELU

    from cdgs_gen.eval.backbones import load_clip

    model = open_clip.create_model("ViT-B-32", pretrained=None)
    torch.save(model.state_dict(), tmp_path / "open_clip_ViT-B-32_openai.bin")
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path))
    clip = load_clip("ViT-B-32")
    acts = [m for m in clip.model.modules() if isinstance(m, (QuickGELU, torch.nn.GELU))]
    assert acts and all(isinstance(m, QuickGELU) for m in acts)
    assert torch.equal(clip.model.visual.conv1.weight, model.visual.conv1.weight)  # the file's weights


def test_intra_lpips_in_chunks_of_pairs_is_the_same_number():
    import lpips

    from cdgs_gen.eval.functional.image import intra_lpips

    net = lpips.LPIPS(net="vgg", pnet_rand=True, verbose=False)
    images = torch.rand(1, 3, 64, 320, generator=torch.Generator().manual_seed(0)) * 2 - 1  # 5 views, 10 pairs
    full = intra_lpips(images, net, crop=64, stride=64, pair_batch=None)
    for chunk in (1, 3, 4):
        assert abs(float(intra_lpips(images, net, crop=64, stride=64, pair_batch=chunk) - full)) < 1e-6
    with pytest.raises(ValueError, match="pair_batch"):
        intra_lpips(images, net, crop=64, stride=64, pair_batch=0)


def test_subject_consistency_weighs_videos_by_frame_pairs_as_vbench():
    """VBench's overall subject consistency is sim / cnt over every frame pair of every video: a 9-frame video at 1.0
    and a 3-frame one at 0.25 give (8 * 1 + 2 * 0.25) / 10, not their plain mean; temporal flickering stays a plain
    mean over videos."""
    still = torch.zeros(9, 3, 8, 8, dtype=torch.uint8)
    still[:, 0] = 200  # every frame red
    metric = SubjectConsistency(_DominantChannel(), allow_random_weights=True)
    assert metric(still).item() == pytest.approx(1.0)
    short = torch.zeros(3, 3, 8, 8, dtype=torch.uint8)
    for k in range(3):
        short[k, k] = 200  # red, green, blue: every pair of frames has cosine 1/4 (previous and first alike)
    assert metric(short).item() == pytest.approx(0.25, abs=1e-6)
    assert metric.compute().item() == pytest.approx((8 * 1.0 + 2 * 0.25) / 10, abs=1e-6)
    flicker = TemporalFlickering()
    flicker.update(still)
    flicker.update(torch.tensor([0, 255], dtype=torch.uint8).view(2, 1, 1, 1).expand(2, 3, 4, 4))
    assert flicker.compute().item() == pytest.approx(0.5)


class _DominantChannel(nn.Module):
    """A DINO stand-in: a frame's feature is the one-hot of its dominant colour channel times sqrt(3/4), plus a
    constant sqrt(1/4) coordinate, so frames of different colours have cosine 1/4 and frames of one colour 1."""

    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(1))

    def forward(self, pixels):
        one_hot = torch.nn.functional.one_hot(pixels.mean(dim=(2, 3)).argmax(dim=1), 3).float()
        return torch.cat([one_hot * math.sqrt(0.75), torch.full_like(one_hot[:, :1], math.sqrt(0.25))], dim=-1)


def test_intra_style_resizes_the_shorter_side_to_the_view_size_as_syncdiffusion():
    """SyncDiffusion's eval applies T.Resize(512) before cropping 512-px views: a 256 x 1536 panorama is scored as its
    512 x 3072 resize (15 pairs of 6 views), and a panorama already 512 high is untouched."""
    from torchvision.transforms import InterpolationMode
    from torchvision.transforms import functional as TF

    from cdgs_gen.eval.functional.image import intra_style_loss

    def features(views):
        pooled = torch.nn.functional.avg_pool2d(views, 16)
        return [pooled, pooled**2]

    small = torch.rand(1, 3, 256, 1536, generator=torch.Generator().manual_seed(0)) * 2 - 1
    resized = TF.resize(small[0], 512, interpolation=InterpolationMode.BILINEAR, antialias=True)[None]
    assert resized.shape[-2:] == (512, 3072)
    got = intra_style_loss(small, features, crop=512, stride=512)
    assert torch.allclose(got, intra_style_loss(resized, features, crop=512, stride=512))
    assert not torch.allclose(got, intra_style_loss(small, features, crop=256, stride=256))


class _MeanColourClip:
    """A CLIP stand-in for the consistency formula: the feature of a preprocessed frame is its mean colour."""

    image_size = 224

    def encode_normalized(self, pixels):
        return pixels.mean(dim=(2, 3)) + 3.0  # shifted so the cosines are positive and informative


def test_background_consistency_is_the_subject_formula_on_vbench_clip_features():
    from cdgs_gen.eval.functional.video import background_consistency, clip_preprocess, consistency_from_features

    still = torch.full((4, 3, 48, 64), 120, dtype=torch.uint8)
    assert float(background_consistency(still, _MeanColourClip())) == pytest.approx(1.0)
    moving = torch.randint(0, 256, (5, 3, 48, 64), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    expected = consistency_from_features(_MeanColourClip().encode_normalized(clip_preprocess(moving)))
    got = background_consistency(moving, _MeanColourClip())
    assert float(got) == pytest.approx(float(expected)) and float(got) < 1.0


class _StubRaft(torch.nn.Module):
    """Flow of a given magnitude per call (all pixels), recording the inputs it gets."""

    def __init__(self, magnitudes):
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros(1))
        self.magnitudes, self.calls = list(magnitudes), []

    def forward(self, a, b, num_flow_updates=12):
        self.calls.append((tuple(a.shape), float(a.min()), float(a.max()), num_flow_updates))
        m = self.magnitudes[len(self.calls) - 1]
        flow = torch.zeros(1, 2, *a.shape[-2:])
        flow[:, 0] = m
        return [flow * 0.5, flow]  # RAFT returns every update; the last is used


def test_dynamic_degree_follows_vbench_thresholds_and_counts():
    """128 x 132 frames at 8 fps: threshold 6 * 128 / 256 = 3.0; 16 frames need round(4 * 16 / 16) = 4 moving pairs.
    Frames are padded to a multiple of 8 (132 -> 136) and scaled to [-1, 1]; RAFT runs 20 updates."""
    from cdgs_gen.eval.functional.video import dynamic_degree

    video = torch.randint(0, 256, (16, 3, 128, 132), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    assert float(dynamic_degree(video, _StubRaft([3.1] * 15))) == 1.0
    assert float(dynamic_degree(video, _StubRaft([2.9] * 15))) == 0.0
    assert float(dynamic_degree(video, _StubRaft([3.1] * 3 + [0.0] * 12))) == 0.0  # 3 < 4 moving pairs
    raft = _StubRaft([3.1] * 4 + [0.0] * 11)
    assert float(dynamic_degree(video, raft)) == 1.0
    assert len(raft.calls) == 4  # VBench stops at the 4th moving pair
    shape, low, high, updates = raft.calls[0]
    assert shape == (1, 3, 128, 136) and low >= -1 and high <= 1 and updates == 20
    # 24 fps: every 3rd frame (16 of 48), the same threshold
    raft24 = _StubRaft([3.1] * 15)
    assert float(dynamic_degree(video.repeat(3, 1, 1, 1), raft24, fps=24.0)) == 1.0 and len(raft24.calls) == 4
    # 4 fps: every frame and the same threshold (VBench's current code: its max(1, 8 / fps) factor was removed)
    assert float(dynamic_degree(video, _StubRaft([3.1] * 15), fps=4.0)) == 1.0
    assert float(dynamic_degree(video, _StubRaft([2.9] * 15), fps=4.0)) == 0.0
    with pytest.raises(ValueError, match="fps"):
        dynamic_degree(video, _StubRaft([1.0]), fps=0)


def test_raft_loader_reads_torchvision_c_t_v1_file(tmp_path, monkeypatch):
    from torchvision.models.optical_flow import raft_large

    from cdgs_gen.eval.backbones import RAFT_FILE, is_pretrained, load_raft

    reference = raft_large(weights=None)
    torch.save(reference.state_dict(), tmp_path / RAFT_FILE)
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path))
    model = load_raft()
    assert is_pretrained(model)
    first = next(iter(reference.state_dict()))
    assert torch.equal(model.state_dict()[first], reference.state_dict()[first])


def test_vgg19_style_loader_reads_torchvision_vgg19_file(tmp_path, monkeypatch):
    from torchvision.models import vgg19

    torch.manual_seed(0)
    reference = vgg19()
    # torchvision's file layout (features.* and classifier.*), stored in half precision to keep the file small
    torch.save({k: v.half() for k, v in reference.state_dict().items()}, tmp_path / bb.VGG19_FILE)
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path))
    features = bb.load_vgg19_style()
    assert bb.is_pretrained(features) and len(features.features) == max(bb.STYLE_LAYERS) + 1
    assert torch.equal(features.features[10].weight, reference.features[10].weight.half().float())


def test_aesthetic_head_loader_reads_the_laion_linear_file(tmp_path, monkeypatch):
    torch.manual_seed(0)
    reference = nn.Linear(768, 1)
    torch.save(reference.state_dict(), tmp_path / bb.AESTHETIC_FILE)
    monkeypatch.setenv("CDGS_EVAL_WEIGHTS", str(tmp_path))
    head = bb.load_aesthetic_head()
    assert (
        bb.is_pretrained(head)
        and torch.equal(head.weight, reference.weight)
        and torch.equal(head.bias, reference.bias)
    )


def test_dino_loader_reads_a_hub_layout_directory(tmp_path):
    from transformers import ViTConfig, ViTModel

    torch.manual_seed(0)
    config = ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=16)
    ViTModel(config, add_pooling_layer=False).save_pretrained(tmp_path / "dino")
    dino = bb.load_dino(str(tmp_path / "dino"))
    assert bb.is_pretrained(dino)
    frames = torch.randn(2, 3, 224, 336)
    with torch.no_grad():
        features = dino(frames)
        direct = ViTModel.from_pretrained(tmp_path / "dino", add_pooling_layer=False)(
            pixel_values=frames, interpolate_pos_encoding=True
        ).last_hidden_state[:, 0]
    assert features.shape == (2, 32) and torch.allclose(features, direct, atol=1e-6)


# -- VBench's dtype path, step by step (vbench/utils.py: load_video -> torch.Tensor(frames), float32 0..255) --------


def _vbench_video(seed=0, shape=(3, 300, 500, 3)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def _as_vbench_loads(frames):
    """VBench's load_video: ``torch.Tensor(frames).permute(0, 3, 1, 2)``, float32 values 0..255."""
    return torch.Tensor(frames).permute(0, 3, 1, 2)


def test_dino_clip_and_imaging_preprocessing_equal_vbench_float_path_exactly():
    from torchvision import transforms
    from torchvision.transforms import InterpolationMode

    from cdgs_gen.eval.functional.video import (
        CLIP_MEAN,
        CLIP_STD,
        IMAGENET_MEAN,
        IMAGENET_STD,
        clip_preprocess,
        dino_preprocess,
        imaging_quality_preprocess,
    )

    frames = _vbench_video(shape=(3, 300, 700, 3))
    uint8 = torch.from_numpy(frames).permute(0, 3, 1, 2).contiguous()
    loaded = _as_vbench_loads(frames)
    dino = transforms.Compose(
        [
            transforms.Resize(size=224, antialias=False),
            transforms.Lambda(lambda x: x.float().div(255.0)),
            transforms.Normalize(IMAGENET_MEAN, IMAGENET_STD),
        ]
    )
    clip = transforms.Compose(
        [
            transforms.Resize(224, interpolation=InterpolationMode.BICUBIC, antialias=False),
            transforms.CenterCrop(224),
            transforms.Lambda(lambda x: x.float().div(255.0)),
            transforms.Normalize(CLIP_MEAN, CLIP_STD),
        ]
    )
    scale = 512.0 / 700
    imaging = transforms.Resize(size=(int(scale * 300), int(scale * 700)), antialias=False)(loaded) / 255.0
    for video in (uint8, uint8.float() / 255):  # float [0, 1] frames are the file's values first
        assert float((dino_preprocess(video) - dino(loaded)).abs().max()) == 0.0
        assert float((clip_preprocess(video) - clip(loaded)).abs().max()) == 0.0
        assert float((imaging_quality_preprocess(video, "longer") - imaging).abs().max()) == 0.0
    # the uint8 path (rounded, bicubic overshoot clamped) is a different number: the step this checks
    assert float((clip_preprocess(uint8, dtype="uint8") - clip(loaded)).abs().max()) > 1e-3


def test_overall_consistency_preprocessing_is_vbench_uint8_decord_path():
    """Overall consistency reads frames through decord's torch bridge (uint8) and resizes those."""
    from torchvision import transforms
    from torchvision.transforms import InterpolationMode

    from cdgs_gen.eval.functional.video import CLIP_MEAN, CLIP_STD, clip_preprocess

    frames = torch.from_numpy(_vbench_video(seed=1, shape=(2, 240, 360, 3))).permute(0, 3, 1, 2).contiguous()
    clip = transforms.Compose(
        [
            transforms.Resize(224, interpolation=InterpolationMode.BICUBIC, antialias=False),
            transforms.CenterCrop(224),
            transforms.Lambda(lambda x: x.float().div(255.0)),
            transforms.Normalize(CLIP_MEAN, CLIP_STD),
        ]
    )
    assert float((clip_preprocess(frames, dtype="uint8") - clip(frames)).abs().max()) == 0.0
    with pytest.raises(ValueError, match="dtype"):
        clip_preprocess(frames, dtype="float16")


def test_dynamic_degree_refuses_frames_torchvision_raft_cannot_run():
    from cdgs_gen.eval.functional.video import dynamic_degree

    small = torch.zeros(4, 3, 64, 200, dtype=torch.uint8)
    raft = _StubRaft([0.0] * 3)
    with pytest.raises(ValueError, match="at least 128 px on each side for torchvision.s RAFT, got 64 x 200"):
        dynamic_degree(small, raft)
    assert raft.calls == []  # refused before RAFT ran
    assert float(dynamic_degree(torch.zeros(4, 3, 121, 128, dtype=torch.uint8), _StubRaft([0.0] * 3))) == 0.0


def test_compute_before_update_warns_and_returns_nan_as_torchmetrics_does():
    from torchmetrics.aggregation import MeanMetric

    from cdgs_gen.eval import TemporalFlickering

    for metric in (TemporalFlickering(), MeanMetric()):
        with pytest.warns(UserWarning, match="called before the ``update``"):
            value = metric.compute()
        assert torch.isnan(value)
