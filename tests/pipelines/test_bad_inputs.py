"""Every bad input refused in one clear line, before any work, leaving nothing behind.

Three entry points: ``cdgs-gen`` (exit 2, one line on stderr, no output folder created), ``cdgs-eval`` (exit 2, one
line) and the pipelines' Python API (a ``ValueError`` naming the argument).
"""

import json
import math

import pytest
import torch

from cdgs_gen import CDGSConfig
from cdgs_gen.apps import cli
from cdgs_gen.eval import evaluate
from cdgs_gen.few_steps import at_steps
from cdgs_gen.pipelines.pipeline_cdgs_long_video import CDGSLongVideoPipeline
from cdgs_gen.pipelines.pipeline_cdgs_panorama import CDGSPanoramaPipeline
from cdgs_gen.testing.tiny_components import tiny_cogvideox_components, tiny_sd_components

# -- cdgs-gen --------------------------------------------------------------------------------------------------------

TXT = "a lake\n"
# (name, prompt file name, its bytes, extra argv, what the one line must say)
CLI_CASES = [
    ("missing file", None, None, [], "does not exist"),
    ("directory", "dir", None, [], "is a directory"),
    ("a device through a symlink", "dev.txt", "/dev/zero", [], "is a character device (through the symbolic link"),
    ("a broken symlink", "gone.txt", "/nonexistent/prompts.txt", [], "is a broken symbolic link"),
    ("wrong suffix", "p.csv", b"a lake\n", [], "must be .txt or .jsonl"),
    ("empty", "p.txt", b"", [], "has no prompts"),
    ("only comments", "p.txt", b"# nothing\n\n", [], "has no prompts"),
    ("binary", "p.txt", b"a lake\x00\x01\x02", [], "binary"),
    ("latin-1", "p.txt", "caf\xe9\n".encode("latin-1"), [], "not UTF-8"),
    ("bom comment only", "p.txt", "\ufeff# comment\n".encode(), [], "has no prompts"),
    ("jsonl not json", "p.jsonl", b"{prompt: 1}\n", [], "not valid JSON"),
    ("jsonl deeply nested", "p.jsonl", b"[" * 100000 + b"]" * 100000 + b"\n", [], "nested too deeply"),
    ("jsonl array", "p.jsonl", b'["a lake"]\n', [], "must be an object"),
    ("jsonl number", "p.jsonl", b"3\n", [], "must be an object"),
    ("jsonl no prompt", "p.jsonl", b'{"seed": 1}\n', [], "non-empty string 'prompt'"),
    ("jsonl empty prompt", "p.jsonl", b'{"prompt": "  "}\n', [], "non-empty string 'prompt'"),
    ("jsonl prompt not str", "p.jsonl", b'{"prompt": 3}\n', [], "non-empty string 'prompt'"),
    ("jsonl unknown key", "p.jsonl", b'{"prompt": "a", "colour": 1}\n', [], "unknown key 'colour'"),
    ("jsonl seed float", "p.jsonl", b'{"prompt": "a", "seed": 1.5}\n', [], "'seed' must be int"),
    ("jsonl seed bool", "p.jsonl", b'{"prompt": "a", "seed": true}\n', [], "'seed' must be int"),
    ("jsonl seed negative", "p.jsonl", b'{"prompt": "a", "seed": -1}\n', [], "'seed' must be in"),
    ("jsonl seed 2**70", "p.jsonl", b'{"prompt": "a", "seed": 1180591620717411303424}\n', [], "'seed' must be in"),
    ("jsonl guidance nan", "p.jsonl", b'{"prompt": "a", "guidance_scale": NaN}\n', [], "finite"),
    ("jsonl guidance inf", "p.jsonl", b'{"prompt": "a", "guidance_scale": Infinity}\n', [], "finite"),
    ("jsonl guidance str", "p.jsonl", b'{"prompt": "a", "guidance_scale": "7"}\n', [], "must be float"),
    ("jsonl guidance negative", "p.jsonl", b'{"prompt": "a", "guidance_scale": -1}\n', [], "guidance_scale"),
    ("jsonl steps 0", "p.jsonl", b'{"prompt": "a", "num_inference_steps": 0}\n', [], "num_inference_steps"),
    ("jsonl steps -3", "p.jsonl", b'{"prompt": "a", "num_inference_steps": -3}\n', [], "num_inference_steps"),
    ("jsonl width 0", "p.jsonl", b'{"prompt": "a", "width": 0}\n', [], "width"),
    ("jsonl height -64", "p.jsonl", b'{"prompt": "a", "height": -64}\n', [], "height"),
    ("jsonl candidates 0", "p.jsonl", b'{"prompt": "a", "num_candidates": 0}\n', [], "num_candidates"),
    ("jsonl stride 0", "p.jsonl", b'{"prompt": "a", "stride": 0}\n', [], "stride"),
    ("jsonl method", "p.jsonl", b'{"prompt": "a", "method": "magic"}\n', [], "item p0001-s0: `method` must be one of"),
    ("jsonl width not multiple", "p.jsonl", b'{"prompt": "a", "width": 517}\n', [], "width"),
    ("jsonl stride too big", "p.jsonl", b'{"prompt": "a", "stride": 999}\n', [], "stride"),
    ("seeds huge", "p.txt", TXT, ["--seeds", "99999999999999999999"], "--seeds must be in"),
    ("seeds range huge", "p.txt", TXT, ["--seeds", "0-99999999999"], "--seeds must be in"),
    ("seeds too many", "p.txt", TXT, ["--seeds", "0-200000"], "more than"),
    ("seeds negative", "p.txt", TXT, ["--seeds", "-1"], "--seeds must look like"),
    ("seeds backwards", "p.txt", TXT, ["--seeds", "9-3"], "--seeds must look like"),
    ("seeds words", "p.txt", TXT, ["--seeds", "some"], "--seeds must look like"),
    ("seeds repeated", "p.txt", TXT, ["--seeds", "1,1"], "repeats a seed"),
    ("seeds empty", "p.txt", TXT, ["--seeds", ""], "--seeds must look like"),
    ("width 0", "p.txt", TXT, ["--width", "0"], "--width must be an int >= 1"),
    ("height 0", "p.txt", TXT, ["--height", "0"], "--height must be an int >= 1"),
    ("width negative", "p.txt", TXT, ["--width", "-512"], "--width must be an int >= 1"),
    ("width odd", "p.txt", TXT, ["--width", "500"], "width"),
    ("width not int", "p.txt", TXT, ["--width", "wide"], "invalid int value"),
    ("steps 0", "p.txt", TXT, ["--steps", "0"], "--steps must be an int >= 1"),
    ("steps negative", "p.txt", TXT, ["--steps", "-3"], "--steps must be an int >= 1"),
    ("candidates 0", "p.txt", TXT, ["--num-candidates", "0"], "--num-candidates must be an int >= 1"),
    ("stride 0", "p.txt", TXT, ["--stride", "0"], "--stride must be an int >= 1"),
    ("stride too big", "p.txt", TXT, ["--stride", "1000"], "stride"),
    ("guidance inf", "p.txt", TXT, ["--guidance-scale", "inf"], "--guidance-scale must be a finite number"),
    ("guidance nan", "p.txt", TXT, ["--guidance-scale", "nan"], "--guidance-scale must be a finite number"),
    ("guidance negative", "p.txt", TXT, ["--guidance-scale", "-2"], "--guidance-scale must be a finite number"),
    ("guidance words", "p.txt", TXT, ["--guidance-scale", "high"], "invalid float value"),
    ("method", "p.txt", TXT, ["--method", "magic"], "--method must be one of"),
    ("scheduler", "p.txt", TXT, ["--scheduler", "pndm"], "invalid choice"),
    ("dtype", "p.txt", TXT, ["--dtype", "float8"], "invalid choice"),
    ("max batch windows 0", "p.txt", TXT, ["--max-batch-windows", "0"], "--max-batch-windows must be >= 1"),
    ("device tpu9", "p.txt", TXT, ["--device", "tpu9"], "--device"),
    ("device cuda:7", "p.txt", TXT, ["--device", "cuda:7"], "--device 'cuda:7' is not available"),
    ("device garbage", "p.txt", TXT, ["--device", "c p u"], "--device"),
    ("unknown flag", "p.txt", TXT, ["--colour", "red"], "unrecognized arguments"),
    ("syncdiffusion stride 0", "p.txt", TXT, ["--method", "syncdiffusion", "--stride", "0"], "--stride"),
]
VIDEO_CLI_CASES = [
    ("frames 0", ["--num-frames", "0"], "--num-frames must be an int >= 1"),
    ("frames not 4k+1", ["--num-frames", "50"], "num_frames"),
    ("frames too few", ["--num-frames", "5"], "--num-frames 5: the bundled demo model makes videos of at least 13"),
    ("fps 0", ["--fps", "0"], "--fps must be >= 1"),
    ("fps negative", ["--fps", "-8"], "--fps must be >= 1"),
    ("video method syncdiffusion", ["--method", "syncdiffusion"], "--method must be one of"),
]


def _assert_one_line(err: str, prog: str, needle: str) -> None:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"{prog}") and "error" in lines[0], lines[0]
    assert needle in lines[0], lines[0]


@pytest.mark.parametrize("name,filename,content,argv,needle", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cdgs_gen_refuses(tmp_path, capsys, name, filename, content, argv, needle):
    prompts = tmp_path / (filename or "missing.txt")
    if filename == "dir":
        prompts.mkdir()
    elif "symlink" in name:
        prompts.symlink_to(content)
    elif content is not None:
        prompts.write_bytes(content if isinstance(content, bytes) else content.encode())
    out = tmp_path / "out" / "nested"
    code = cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", *argv])
    assert code == 2
    _assert_one_line(capsys.readouterr().err, "cdgs-gen", needle)
    assert not (tmp_path / "out").exists()  # nothing left behind


@pytest.mark.parametrize("name,argv,needle", VIDEO_CLI_CASES, ids=[c[0] for c in VIDEO_CLI_CASES])
def test_cdgs_gen_video_refuses(tmp_path, capsys, name, argv, needle):
    prompts = tmp_path / "p.txt"
    prompts.write_text("a fox\n")
    out = tmp_path / "out"
    code = cli.main(["video", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", *argv])
    assert code == 2
    _assert_one_line(capsys.readouterr().err, "cdgs-gen", needle)
    assert not out.exists()


def test_cdgs_gen_refuses_an_existing_file_as_out_and_a_bad_manifest(tmp_path, capsys):
    prompts = tmp_path / "p.txt"
    prompts.write_text(TXT)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(blocker), "--device", "cpu"]) == 2
    _assert_one_line(capsys.readouterr().err, "cdgs-gen", "not a folder")
    out = tmp_path / "out"
    out.mkdir()
    (out / "manifest.jsonl").write_text('["not", "an", "object"]\n')
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), "--device", "cpu"]) == 2
    _assert_one_line(capsys.readouterr().err, "cdgs-gen", "not a manifest line")
    assert sorted(p.name for p in out.iterdir()) == ["manifest.jsonl"]


# -- cdgs-eval -------------------------------------------------------------------------------------------------------


def _png(path, size=(64, 32)):
    from PIL import Image

    Image.new("RGB", size, (120, 40, 200)).save(path)


EVAL_CASES = [
    "missing",
    "a file",
    "empty",
    "corrupt image",
    "truncated image",
    "manifest object",
    "outside",
    "manifest names a missing image",
]


@pytest.mark.parametrize("case", EVAL_CASES)
def test_cdgs_eval_refuses(tmp_path, capsys, case):
    folder = tmp_path / "runs"
    needle = {
        "missing": "is not a directory",
        "a file": "is not a directory",
        "empty": "no images or videos",
        "corrupt image": "not a readable image",
        "truncated image": "not a readable image",
        "manifest object": "not a manifest line",
        "outside": "is outside the folder",
        "manifest names a missing image": "file 'gone.png' is missing from",
    }[case]
    if case == "a file":
        folder.write_text("x")
    elif case != "missing":
        folder.mkdir()
    if case == "corrupt image":
        (folder / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    if case == "truncated image":
        _png(folder / "b.png")
        data = (folder / "b.png").read_bytes()
        (folder / "b.png").write_bytes(data[: len(data) // 2])
    if case == "manifest object":
        _png(folder / "a.png")
        (folder / "manifest.jsonl").write_text('{"file": "a.png"}\n42\n')
    if case == "outside":
        (folder / "manifest.jsonl").write_text('{"file": "../../etc/passwd"}\n')
    if case == "manifest names a missing image":
        (folder / "manifest.jsonl").write_text('{"file": "gone.png"}\n')
    argv = [str(folder), "--metrics", "intra_lpips", "--allow-random-weights", "--out", str(tmp_path / "e")]
    code = evaluate.main(argv)
    assert code == 2
    _assert_one_line(capsys.readouterr().err, "cdgs-eval", needle)


@pytest.mark.parametrize(
    "extra,needle",
    [
        (["--imaging-quality-mode", "square"], "--imaging-quality-mode: invalid choice: 'square'"),
        (["--metrics", "motion_smoothness"], "--metrics: invalid choice: 'motion_smoothness'"),
        (["--metrics", "clip_score", "--crop", "64"], "a.png: a 64x64 px panorama cannot take --crop 64: clip_score"),
        (
            ["--metrics", "intra_lpips", "--crop", "64"],
            "intra_lpips compares pairs of views and 64-px views at stride",
        ),
        (["--metrics", "intra_style", "--crop", "128"], "a.png: a 64x64 px panorama cannot take --crop 128: intra_st"),
        (["--metrics", "intra_lpips"], "cannot take views as high as the panorama (64 px, stride 64): intra_lpips"),
        (["--metrics", "intra_lpips", "--crop", "0"], "`crop` (--crop) must be an int >= 1, got 0"),
    ],
    ids=["imaging mode", "motion smoothness", "clip view", "one lpips view", "style crop", "default view", "crop 0"],
)
def test_cdgs_eval_refuses_arguments(tmp_path, capsys, extra, needle):
    folder = tmp_path / "runs"
    folder.mkdir()
    _png(folder / "a.png", size=(64, 64))
    (folder / "a.txt").write_text("a lake")
    try:
        code = evaluate.main([str(folder), "--allow-random-weights", "--out", str(tmp_path / "e"), *extra])
    except SystemExit as exit_:  # argparse's choices
        code = exit_.code
    assert code == 2
    _assert_one_line(capsys.readouterr().err, "cdgs-eval", needle)
    assert not (tmp_path / "e" / "results.json").exists()


def test_cdgs_eval_tolerates_a_torn_last_line_and_counts_a_duplicate_once(tmp_path):
    from cdgs_gen.eval.evaluate import discover

    folder = tmp_path / "runs"
    folder.mkdir()
    _png(folder / "a.png")
    _png(folder / "b.png")
    row_a = json.dumps({"id": "p0001-s0", "file": "a.png", "method": "cdgs"})
    row_b = json.dumps({"id": "p0002-s0", "file": "b.png", "method": "cdgs"})
    (folder / "manifest.jsonl").write_text(f"{row_a}\n{row_b}\n{row_a}\n{row_b[:20]}")
    assert sorted(item.path.name for item in discover(folder)) == ["a.png", "b.png"]


# -- the pipelines' Python API ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sd(tmp_path_factory):
    pipe = CDGSPanoramaPipeline(**tiny_sd_components(tmp_path_factory.mktemp("sd")))
    pipe.set_progress_bar_config(disable=True)
    return pipe


@pytest.fixture(scope="module")
def video():
    pipe = CDGSLongVideoPipeline(**tiny_cogvideox_components())
    pipe.set_progress_bar_config(disable=True)
    return pipe


SD_BASE = dict(prompt="a canyon", height=64, width=256, num_inference_steps=3, output_type="latent")
B_AT_3 = at_steps(CDGSConfig(), 3).population  # the population of a default call at 3 steps (cdgs_gen.few_steps)
NAN, INF = math.nan, math.inf
SD_CASES = [
    ("num_inference_steps", 0),
    ("num_inference_steps", -3),
    ("num_inference_steps", 2.5),
    ("guidance_scale", NAN),
    ("guidance_scale", INF),
    ("guidance_scale", "7"),
    ("eta", NAN),
    ("eta", INF),
    ("eta", -1.0),
    ("output_type", "jpeg2000"),
    ("height", 0),
    ("height", 60),
    ("width", 0),
    ("width", -256),
    ("width", 100),
    ("window_size", 0),
    ("window_size", 64),
    ("stride", 0),
    ("stride", 17),
    ("method", "magic"),
    ("num_candidates", 0),
    ("num_candidates", 2.5),
    ("num_images_per_prompt", 0),
    ("elite_fraction", 0.0),
    ("elite_fraction", 1.5),
    ("elite_fraction", NAN),
    ("max_resample", 0),
    ("exploration_end", -0.1),
    ("exploration_end", NAN),
    ("pruning_end", 1.5),
    ("inversion_fraction", 0.0),
    ("max_batch_windows", 0),
    ("prompt_layout", "diagonal"),
    ("decode_mode", "fast"),
    ("sync_weight", NAN),
    ("sync_weight", -1.0),
    ("sync_decay", 0.0),
    ("sync_steps", -1),
    ("guidance_rescale", 2.0),
    ("guidance_rescale", NAN),
    ("search", {"method": "cdgs"}),
    ("inversion_guidance_scale", -1.0),
    ("inversion_guidance_scale", NAN),
    ("ip_adapter_image", "an image"),
]


@pytest.mark.parametrize("name,value", SD_CASES, ids=[f"{n}={v!r}" for n, v in SD_CASES])
def test_panorama_pipeline_refuses(sd, name, value):
    kwargs = {**SD_BASE, name: value}
    if name == "stride":
        kwargs["window_size"] = 16
    with pytest.raises(ValueError, match=name.split("_adapter")[0] if name != "search" else "search"):
        sd(**kwargs)


@pytest.mark.parametrize(
    "latents,needle",
    [
        (torch.full((B_AT_3, 4, 8, 32), math.nan), "NaN or infinite"),
        (torch.full((B_AT_3, 4, 8, 32), math.inf), "NaN or infinite"),
        (torch.zeros(B_AT_3, 4, 8, 40), "must have shape"),
        (torch.zeros(B_AT_3 + 1, 4, 8, 32), "must have shape"),
        (torch.zeros(B_AT_3, 4, 8, 32, dtype=torch.int64), "floating-point"),
        ("noise", "floating-point"),
    ],
)
def test_panorama_pipeline_refuses_bad_latents(sd, latents, needle):
    with pytest.raises(ValueError, match=needle):
        sd(**SD_BASE, latents=latents)


VIDEO_BASE = dict(prompt="a fox", height=64, width=64, num_frames=17, num_inference_steps=3, max_sequence_length=16)
VIDEO_CASES = [
    ("num_frames", 0),
    ("window_frames", 0),
    ("window_frames", 99),
    ("stride", 0),
    ("first_latent_weight", 0.0),
    ("first_latent_weight", NAN),
    ("prompt_layout", "space"),
    ("num_inference_steps", 0),
    ("guidance_scale", NAN),
    ("output_type", "gif"),
    ("eta", 0.5),  # CogVideoXDDIM's step has no noise term
    ("num_videos_per_prompt", 0),
    ("method", "syncdiffusion"),
]


@pytest.mark.parametrize("name,value", VIDEO_CASES, ids=[f"{n}={v!r}" for n, v in VIDEO_CASES])
def test_video_pipeline_refuses(video, name, value):
    with pytest.raises(ValueError, match=name):
        video(**{**VIDEO_BASE, name: value})


def test_a_frame_count_that_is_not_4k_plus_1_is_made_as_the_parent_makes_it_with_a_warning(video, caplog):
    """CogVideoXPipeline takes (num_frames - 1) // 4 + 1 latent frames of any num_frames (diffusers' own tests call it
    with 8): so does the CDGS pipeline, and it says so in one warning."""
    import logging

    with caplog.at_level(logging.WARNING):
        odd = video(**{**VIDEO_BASE, "num_frames": 18}, output_type="latent", generator=torch.manual_seed(0)).frames
    assert "`num_frames` - 1 should be divisible by 4: 18 gives 5 latent frames" in caplog.text
    assert odd.shape[1] == (18 - 1) // 4 + 1 == 5
    even = video(**{**VIDEO_BASE, "num_frames": 17}, output_type="latent", generator=torch.manual_seed(0)).frames
    assert torch.equal(odd, even)  # 18 frames are 17's latents, as the parent floors them


def test_video_pipeline_refuses_bad_latents(video):
    with pytest.raises(ValueError, match="must have shape"):
        video(**VIDEO_BASE, latents=torch.zeros(B_AT_3, 4, 4, 8, 8))
    with pytest.raises(ValueError, match="NaN"):
        video(**VIDEO_BASE, latents=torch.full((B_AT_3, 5, 4, 8, 8), math.nan))


@pytest.mark.parametrize(
    "field,value",
    [("eta", NAN), ("eta", INF), ("global_view_end", NAN), ("global_view_weight", 0.0), ("prune_every", 0)],
)
def test_config_refuses_non_finite_and_out_of_range(field, value):
    with pytest.raises(ValueError, match=field):
        CDGSConfig(**{field: value})


def test_a_full_disk_is_one_line_and_leaves_no_partial(tmp_path, capsys, monkeypatch):
    import errno

    from PIL import Image

    prompts = tmp_path / "p.txt"
    prompts.write_text(TXT)
    out = tmp_path / "out"

    def full(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Image.Image, "save", full)
    code = cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", "--steps", "2"])
    assert code == 2
    err = capsys.readouterr().err  # the progress bars of the work under way, then one error line
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and "cannot write p0001-s0" in errors[0] and "No space left on device" in errors[0]
    assert "Traceback" not in err
    assert list(out.iterdir()) == []  # no partial file, no manifest line, no claim (nor the claims folder)


def test_cdgs_eval_on_a_one_frame_video_prints_its_error_on_its_own_line(tmp_path, capsys):
    """The progress bar is closed before the error: the message starts its own line and nothing follows it."""
    import imageio.v3 as iio
    import numpy as np

    folder = tmp_path / "runs"
    folder.mkdir()
    iio.imwrite(folder / "one.gif", np.zeros((1, 16, 16, 3), np.uint8))
    argv = [str(folder), "--metrics", "temporal_flickering", "--out", str(tmp_path / "e")]
    assert evaluate.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.replace("\r", "\n").splitlines()
    errors = [line for line in lines if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith("cdgs-eval: error:") and "F >= 2" in errors[0], err
    assert err.rstrip().endswith(errors[0])  # the bar is not reprinted after it
