"""The CLI's anchored items (jsonl ``image`` / ``image_position``, ``video`` / ``keyframes``) and ``--stream``: files
relative to the prompt file and inside its folder, read before any work, part of each item's key."""

import json

import imageio.v3 as iio
import numpy as np
import pytest
from PIL import Image

from cdgs_gen.apps import cli


def _setup(tmp_path):
    root = tmp_path / "job"
    (root / "anchors").mkdir(parents=True)
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 128, 3), dtype=np.uint8)).save(root / "anchors" / "photo.png")
    iio.imwrite(root / "anchors" / "clip.gif", rng.integers(0, 255, (5, 64, 64, 3), dtype=np.uint8), duration=125)
    return root


def _jsonl(path, *rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return path


def _run(*argv, steps=2):
    return cli.main([*argv, "--device", "cpu", "--steps", str(steps)])


def test_a_panorama_item_keeps_its_image_and_the_file_is_part_of_its_key(tmp_path):
    root = _setup(tmp_path)
    prompts = _jsonl(
        root / "p.jsonl", {"prompt": "a wide landscape", "image": "anchors/photo.png", "image_position": "center"}
    )
    out = tmp_path / "out"
    assert _run("panorama", "--prompts", str(prompts), "--out", str(out)) == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["arguments"]["image"] == str((root / "anchors" / "photo.png").resolve())
    assert row["arguments"]["image_position"] == "center" and len(row["arguments"]["image_sha256"][0]) == 16
    produced = np.asarray(Image.open(out / row["file"]))
    assert produced.shape == (64, 512, 3)
    # a changed file is a different item: the rerun into the same folder is refused, naming what changed
    Image.fromarray(np.zeros((64, 128, 3), dtype=np.uint8)).save(root / "anchors" / "photo.png")
    assert _run("panorama", "--prompts", str(prompts), "--out", str(out)) == 2


def test_a_streamed_video_continues_its_clip_and_is_written_whole(tmp_path):
    root = _setup(tmp_path)
    prompts = _jsonl(root / "v.jsonl", {"prompt": "a subject moving", "video": "anchors/clip.gif", "num_frames": 65})
    out = tmp_path / "out"
    assert _run("video", "--prompts", str(prompts), "--out", str(out), "--stream", steps=4) == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["arguments"]["stream"] is True and row["arguments"]["video_sha256"]
    assert iio.imread(out / row["file"]).shape[0] == 65
    assert not list(out.glob(".*.partial.*"))  # written through a temporary name, renamed once whole


@pytest.mark.parametrize(
    "row,needle",
    [
        ({"image": "../outside.png"}, "'image' path '../outside.png' leaves the prompt file's folder"),
        ({"image": "anchors/missing.png"}, "'image' file 'anchors/missing.png' does not exist"),
        ({"image": "anchors/broken.png"}, "is not a readable image"),
        ({"image": "anchors/clip.gif"}, "'image' file 'anchors/clip.gif' must be one of .png"),
        ({"image": "ABSOLUTE"}, "is the absolute path"),
        ({"image": 3}, "'image' must be a file path (a string), got 3"),
        ({"image": "anchors/photo.png", "image_position": True}, "'image_position' must be an int (px)"),
        ({"image": "anchors/photo.png", "image_position": 13}, "image_position` 13 px"),
        ({"video": "anchors/clip.gif"}, "unknown key 'video'; allowed: prompt"),
    ],
)
def test_bad_anchor_lines_are_file_line_errors_before_any_work(tmp_path, capsys, row, needle):
    root = _setup(tmp_path)
    (root / "anchors" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 20)
    if row.get("image") == "ABSOLUTE":
        row = {"image": str((root / "anchors" / "photo.png").resolve())}
    prompts = _jsonl(root / "p.jsonl", {"prompt": "a wide landscape", **row})
    out = tmp_path / "out"
    assert _run("panorama", "--prompts", str(prompts), "--out", str(out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    if "image_position" not in row:
        assert f"{prompts}:1:" in err[0]
    assert not out.exists()  # nothing made


def test_absolute_anchor_paths_need_the_flag(tmp_path):
    root = _setup(tmp_path)
    photo = str((root / "anchors" / "photo.png").resolve())
    prompts = _jsonl(tmp_path / "p.jsonl", {"prompt": "a wide landscape", "image": photo})
    out = tmp_path / "out"
    assert _run("panorama", "--prompts", str(prompts), "--out", str(out), "--allow-absolute-paths") == 0
    assert (out / "manifest.jsonl").is_file()


def test_video_keyframes_from_the_prompt_file(tmp_path):
    root = _setup(tmp_path)
    Image.fromarray(np.full((64, 64, 3), 200, dtype=np.uint8)).save(root / "anchors" / "key.png")
    prompts = _jsonl(root / "v.jsonl", {"prompt": "a subject moving", "keyframes": {"0": "anchors/key.png"}})
    out = tmp_path / "out"
    assert _run("video", "--prompts", str(prompts), "--out", str(out), steps=4) == 0
    first = iio.imread(out / "p0001-s0.mp4")[0]
    assert np.abs(first.astype(float) - 200).mean() < 6  # the keyframe is frame 0 (through the MP4 codec)
    bad = _jsonl(root / "b.jsonl", {"prompt": "a subject moving", "keyframes": {"first": "anchors/key.png"}})
    assert _run("video", "--prompts", str(bad), "--out", str(tmp_path / "o2")) == 2


def test_an_items_anchor_blend_reaches_the_pipeline_and_a_bad_one_is_refused(tmp_path, capsys):
    root = _setup(tmp_path)
    row = {"prompt": "a wide landscape", "image": "anchors/photo.png", "image_position": "left", "anchor_blend": 16}
    out = tmp_path / "out"
    assert _run("panorama", "--prompts", str(_jsonl(root / "p.jsonl", row)), "--out", str(out), steps=4) == 0
    assert json.loads((out / "manifest.jsonl").read_text().splitlines()[0])["arguments"]["anchor_blend"] == 16
    bad = _jsonl(root / "q.jsonl", {**row, "anchor_blend": 12})
    assert _run("panorama", "--prompts", str(bad), "--out", str(tmp_path / "bad"), steps=4) != 0
    assert "`anchor_blend` must be an int >= 0 px, a multiple of 8" in capsys.readouterr().err
