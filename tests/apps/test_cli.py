import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import accelerate_cli
from PIL import Image

from cdgs_gen.apps import cli

FAST = ["--method", "multidiffusion", "--steps", "2"]


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_txt_prompts_skip_blanks_and_comments_and_keep_line_numbers(tmp_path):
    lines = cli.parse_prompt_file(
        _write(tmp_path / "p.txt", "# header\n\na lake\n  \na city # not a comment\n"), "panorama"
    )
    assert [(p.line, p.prompt) for p in lines] == [(3, "a lake"), (5, "a city # not a comment")]


def test_jsonl_prompts_carry_typed_overrides(tmp_path):
    text = '{"prompt": "a lake", "seed": 4, "width": 1024}\n{"prompt": "a city", "guidance_scale": 5}\n'
    lines = cli.parse_prompt_file(_write(tmp_path / "p.jsonl", text), "panorama")
    assert lines[0].overrides == {"seed": 4, "width": 1024} and lines[1].overrides == {"guidance_scale": 5}


@pytest.mark.parametrize(
    "text,match",
    [
        ('{"prompt": "ok"}\n{"prompt": "a", "width": "wide"}\n', r"p.jsonl:2: 'width' must be int"),
        ('{"prompt": "ok"}\n\n{not json}\n', r"p.jsonl:3: not valid JSON"),
        ('{"text": "a"}\n', r"p.jsonl:1: .*'prompt'"),
        ('{"prompt": "a", "__import__": "os"}\n', r"p.jsonl:1: unknown key"),
        ('{"prompt": "a", "num_frames": 49}\n', r"p.jsonl:1: unknown key 'num_frames'"),
    ],
)
def test_malformed_lines_are_reported_with_file_and_line(tmp_path, text, match):
    with pytest.raises(cli.CLIError, match=match):
        cli.parse_prompt_file(_write(tmp_path / "p.jsonl", text), "panorama")


def test_seed_ranges():
    assert cli.parse_seeds("0-3") == [0, 1, 2, 3]
    assert cli.parse_seeds("1,4, 7") == [1, 4, 7]
    for bad in ("3-1", "a", "1,1", "-2"):
        with pytest.raises(cli.CLIError, match="--seeds"):
            cli.parse_seeds(bad)


def test_items_and_seeds_do_not_depend_on_the_split():
    lines = [cli.PromptLine(1, "a"), cli.PromptLine(2, "b", {"seed": 9}), cli.PromptLine(5, "c")]
    items = cli.build_items(lines, [0, 1, 2], {"method": "cdgs"})
    assert [i.id for i in items] == [
        "p0001-s0",
        "p0001-s1",
        "p0001-s2",
        "p0002-s9",
        "p0005-s0",
        "p0005-s1",
        "p0005-s2",
    ]
    for count in (1, 2, 3, 5):
        shards = [cli.shard(items, k, count) for k in range(count)]
        flat = [i.id for s in shards for i in s]
        assert sorted(flat) == sorted(i.id for i in items) and len(flat) == len(set(flat))
        assert {i.id: i.seed for s in shards for i in s} == {i.id: i.seed for i in items}


def test_atomic_path_leaves_nothing_on_failure_and_the_file_on_success(tmp_path):
    final = tmp_path / "x.png"
    with pytest.raises(RuntimeError), cli.atomic_path(final) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed")
    assert not final.exists() and list(tmp_path.iterdir()) == []
    with cli.atomic_path(final) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".x.")
        tmp.write_bytes(b"whole")
    assert final.read_bytes() == b"whole" and [p.name for p in tmp_path.iterdir()] == ["x.png"]


def _manifest(out):
    return [json.loads(x) for x in (out / "manifest.jsonl").read_text().splitlines()]


def test_resume_after_a_crash_between_file_and_manifest(tmp_path, capsys):
    prompts = _write(tmp_path / "p.txt", "a wide landscape panorama\na panorama at night\n")
    out = tmp_path / "out"
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", *FAST]) == 0
    assert "bundled demo panorama model" in capsys.readouterr().out
    rows = _manifest(out)
    assert [r["id"] for r in rows] == ["p0001-s0", "p0002-s0"]
    assert rows[0]["file"] == "p0001-s0.png" and rows[0]["seed"] == 0 and rows[0]["model"] == "cdgs-gen-demo"
    assert rows[0]["nfe_total"] == 2 * 7 and "torch" in rows[0]["versions"]
    kept_mtime = (out / "p0001-s0.png").stat().st_mtime_ns
    # simulate: the second file was written, then the process died before its manifest line; a torn line remains
    (out / "manifest.jsonl").write_text(json.dumps(rows[0]) + "\n" + '{"id": "p0002-s0", "fi')
    (out / ".p0003-s0.abc.partial.png").write_bytes(b"half")  # a partial from a kill -9
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", *FAST]) == 0
    assert "resuming" in capsys.readouterr().out
    ids = [r["id"] for r in _manifest_lines(out)]
    assert ids.count("p0001-s0") == 1 and ids.count("p0002-s0") == 1
    assert (out / "p0001-s0.png").stat().st_mtime_ns == kept_mtime  # the finished item was skipped
    assert not list(out.glob(".*partial*"))


def _manifest_lines(out):
    rows = []
    for raw in (out / "manifest.jsonl").read_text().splitlines():
        try:
            rows.append(json.loads(raw))
        except json.JSONDecodeError:
            pass
    return rows


def test_video_cli_writes_an_mp4_per_item(tmp_path):
    prompts = _write(tmp_path / "v.jsonl", '{"prompt": "a blue subject moving", "seed": 3, "num_frames": 17}\n')
    out = tmp_path / "vid"
    assert cli.main(["video", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", *FAST]) == 0
    row = _manifest(out)[0]
    assert row["id"] == "p0001-s3" and row["file"] == "p0001-s3.mp4" and row["arguments"]["num_frames"] == 17
    import imageio.v3 as iio

    assert iio.imread(out / row["file"]).shape[0] == 17


@pytest.mark.parametrize(
    "extra,match",
    [
        (["--method", "greedy"], "--method must be one of"),
        (["--width", "100"], "width"),
        (["--width", "64"], r"--width 64: the bundled demo model makes panoramas at least 128 px wide"),
        (["--num-candidates", "0"], "num-candidates"),
        (["--seeds", "5-1"], "--seeds"),
        (["--model", "no-such-org/no-such-model"], "cannot load model 'no-such-org/no-such-model'"),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2_before_any_work(tmp_path, capsys, extra, match, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    prompts = _write(tmp_path / "p.txt", "a lake\n")
    out = tmp_path / "out"
    code = cli.main(["panorama", "--prompts", str(prompts), "--out", str(out), "--device", "cpu", *FAST, *extra])
    errors = [x for x in capsys.readouterr().err.splitlines() if x.startswith("cdgs-gen: error:")]
    assert code == 2 and len(errors) == 1
    assert __import__("re").search(match, errors[0]), errors
    assert not (out / "manifest.jsonl").exists()


@pytest.mark.parametrize(
    ("kind", "line", "flags", "match"),
    [
        (
            "panorama",
            '{"prompt": "a sky", "height": 128}',
            [],
            r"p\.jsonl:1: 'height' 128: the bundled demo model makes 64-px",
        ),
        ("panorama", '{"prompt": "a sky"}', ["--height", "96"], r"--height 96: the bundled demo model makes 64-px"),
        ("video", '{"prompt": "a fox"}', ["--width", "96"], r"--width 96: the bundled demo model makes 64 x 64"),
    ],
)
def test_a_size_the_demo_model_cannot_make_is_refused_before_it_loads(
    tmp_path, capsys, monkeypatch, kind, line, flags, match
):
    """The demo models denoise windows of one fixed size: a jsonl line (or a flag) asking for another height is
    refused naming the file and line, before the model loads (it used to end in a traceback from the model)."""
    import cdgs_gen.apps.cli.command as command

    def not_loaded(*args, **kwargs):
        raise AssertionError("the model was loaded")

    monkeypatch.setattr(command, "load_pipeline", not_loaded)
    prompts = _write(tmp_path / "p.jsonl", line + "\n")
    out = tmp_path / "out"
    assert cli.main([kind, "--prompts", str(prompts), "--out", str(out), *flags, *FAST]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert __import__("re").search(match, err), err
    assert not out.exists()


def test_the_top_level_help_says_what_the_tool_does_and_version_prints_the_version(capsys):
    import cdgs_gen

    assert cli.main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "panoramas and videos from a prompt file" in text
    assert "The command line: the parser" not in text  # no module docstring for users
    for kind in ("panorama", "video", "app"):
        assert f"cdgs-gen {kind}" in text
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"cdgs-gen {cdgs_gen.__version__}"


def test_missing_prompt_file_and_unwritable_output(tmp_path, capsys):
    assert cli.main(["panorama", "--prompts", str(tmp_path / "none.txt"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    blocker = _write(tmp_path / "file", "x")
    prompts = _write(tmp_path / "p.txt", "a lake\n")
    assert cli.main(["panorama", "--prompts", str(prompts), "--out", str(blocker / "sub")]) == 2
    assert "not writable" in capsys.readouterr().err


@pytest.mark.slow  # several processes
def test_two_accelerate_processes_make_each_item_once(tmp_path):
    prompts = _write(tmp_path / "p.txt", "a wide landscape panorama\na panorama at sunset\n")
    out = tmp_path / "multi"
    cmd = accelerate_cli("panorama", "--prompts", str(prompts), "--seeds", "0-2", "--out", str(out), *FAST)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=300)
    rows = _manifest(out)
    ids = [r["id"] for r in rows]
    assert sorted(ids) == sorted(f"p000{p}-s{s}" for p in (1, 2) for s in range(3)) and len(set(ids)) == 6
    # the same item made by a single process (same thread count) is the same picture: seeds do not depend on the split
    single = tmp_path / "single"
    one = _write(tmp_path / "one.txt", "a wide landscape panorama\n")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "cdgs_gen.apps.cli",
            "panorama",
            "--prompts",
            str(one),
            "--seeds",
            "2",
            "--out",
            str(single),
            "--device",
            "cpu",
            *FAST,
        ],
        check=True,
        env=env,
        capture_output=True,
        timeout=300,
    )
    a = np.asarray(Image.open(out / "p0001-s2.png"))
    b = np.asarray(Image.open(single / "p0001-s2.png"))
    assert np.array_equal(a, b)


def test_scheduler_choice_builds_it_from_the_checkpoint_config_and_is_recorded(tmp_path):
    """--scheduler euler on the demo panorama model: the item is generated with Euler built from the shipped config,
    and the manifest line says which scheduler ran."""
    import json

    from cdgs_gen.apps.cli import main

    prompts = tmp_path / "p.txt"
    prompts.write_text("a panorama at sunset\n")
    out = tmp_path / "out"
    code = main(
        [
            "panorama",
            "--prompts",
            str(prompts),
            "--out",
            str(out),
            "--device",
            "cpu",
            "--steps",
            "4",
            "--method",
            "multidiffusion",
            "--scheduler",
            "euler",
        ]
    )
    assert code == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "EulerDiscreteScheduler"


def test_unknown_scheduler_choice_is_one_line_exit_2(tmp_path, capsys):

    from cdgs_gen.apps.cli import main

    prompts = tmp_path / "p.txt"
    prompts.write_text("a panorama\n")
    assert main(["panorama", "--prompts", str(prompts), "--out", str(tmp_path / "o"), "--scheduler", "pndm"]) == 2
    err = capsys.readouterr().err
    assert "--scheduler" in err and err.count("\n") == 1
    assert not (tmp_path / "o").exists()


def _saved_tiny(tmp_path, name):
    """A tiny FLUX / Wan pipeline saved as a hub checkpoint folder (its parent's model_index.json)."""
    from diffusers import FluxPipeline, WanPipeline

    from cdgs_gen.testing.tiny_components import tiny_flux_components, tiny_wan_components

    folder = tmp_path / name
    if name == "flux":
        FluxPipeline(**tiny_flux_components(tmp_path / "tok")).save_pretrained(folder)
    else:
        WanPipeline(**tiny_wan_components()).save_pretrained(folder)
    return folder


def test_the_cli_picks_the_flux_pipeline_from_model_index_and_refuses_unknown_families(tmp_path, capsys):
    """`cdgs-gen panorama --model <FLUX folder>` loads CDGSFluxPanoramaPipeline (its model_index says FluxPipeline),
    with FLUX's scheduler; an unknown family, or a video model for the panorama command, is one line naming the
    supported ones; a diffusion --scheduler on a flow model is one line too."""
    from cdgs_gen.apps.cli import main

    model = _saved_tiny(tmp_path, "flux")
    prompts = _write(tmp_path / "p.txt", "a harbour\n")
    out = tmp_path / "out"
    # FLUX's window is 128 latent px (1024 px): 2048 px wide is three windows; 32 px high keeps the tiny model fast
    flags = ["--device", "cpu", "--height", "32", "--width", "2048", "--max-batch-windows", "8"]
    code = main(["panorama", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags])
    assert code == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "FlowMatchEulerDiscreteScheduler"
    assert Image.open(out / row["file"]).size == (2048, 32)
    capsys.readouterr()
    odd = tmp_path / "odd"
    odd.mkdir()
    (odd / "model_index.json").write_text(json.dumps({"_class_name": "KandinskyPipeline"}))
    assert main(["panorama", "--prompts", str(prompts), "--out", str(tmp_path / "o2"), "--model", str(odd)]) == 2
    err = capsys.readouterr().err
    assert "KandinskyPipeline" in err and "FluxPipeline" in err and "StableDiffusion3Pipeline" in err
    assert err.count("\n") == 1
    wan = tmp_path / "wan"
    wan.mkdir()
    (wan / "model_index.json").write_text(json.dumps({"_class_name": "WanPipeline"}))
    assert main(["panorama", "--prompts", str(prompts), "--out", str(tmp_path / "o3"), "--model", str(wan)]) == 2
    assert "WanPipeline (video)" in capsys.readouterr().err
    bad = ["--scheduler", "ddim", *flags]
    assert (
        main(
            ["panorama", "--prompts", str(prompts), "--out", str(tmp_path / "o4"), "--model", str(model), *FAST, *bad]
        )
        == 2
    )
    assert "does not fit a flow-matching model" in capsys.readouterr().err


def test_the_cli_picks_the_z_image_pipeline_from_model_index(tmp_path):
    """A saved Z-Image folder (model_index says ZImagePipeline) loads CDGSZImagePanoramaPipeline, Turbo's call
    (no CFG) included; the manifest records the family's flow scheduler."""
    from diffusers import ZImagePipeline

    from cdgs_gen.apps.cli.loading import FAMILIES

    assert FAMILIES["ZImagePipeline"].cls == "CDGSZImagePanoramaPipeline"

    from cdgs_gen.apps.cli import main
    from cdgs_gen.testing.tiny_qwen_components import tiny_zimage_components

    model = tmp_path / "zimage"
    ZImagePipeline(**tiny_zimage_components()).save_pretrained(model)
    prompts = _write(tmp_path / "p.txt", "a harbour\n")
    out = tmp_path / "out"
    flags = ["--device", "cpu", "--height", "32", "--width", "2048", "--guidance-scale", "0"]
    assert main(["panorama", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags]) == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "FlowMatchEulerDiscreteScheduler"
    assert Image.open(out / row["file"]).size == (2048, 32)


def test_the_cli_picks_the_qwen_image_pipeline_from_model_index(tmp_path):
    """A saved Qwen-Image folder loads CDGSQwenImagePanoramaPipeline; ``--negative-prompt " "`` turns on its true CFG
    (the parent's true_cfg_scale of 4, as on its card) and no ``--guidance-scale`` leaves the guidance embedding's
    argument unset, as the parent wants it for a checkpoint without one."""
    from diffusers import QwenImagePipeline

    from cdgs_gen.apps.cli import main
    from cdgs_gen.apps.cli.loading import FAMILIES
    from cdgs_gen.testing.tiny_qwen_components import tiny_qwen_image_components

    assert FAMILIES["QwenImagePipeline"].cls == "CDGSQwenImagePanoramaPipeline"
    model = tmp_path / "qwen"
    QwenImagePipeline(**tiny_qwen_image_components()).save_pretrained(model)
    prompts = _write(tmp_path / "p.txt", "a harbour\n")
    out = tmp_path / "out"
    flags = ["--device", "cpu", "--height", "32", "--width", "1024", "--negative-prompt", " "]
    assert main(["panorama", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags]) == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "FlowMatchEulerDiscreteScheduler"
    assert Image.open(out / row["file"]).size == (1024, 32)


def test_the_cli_picks_the_flux2_klein_pipeline_from_model_index(tmp_path):
    """A saved FLUX.2 [klein] folder loads CDGSFlux2KleinPanoramaPipeline; the CLI passes the prompt by name (the
    parent's first argument is its reference `image`)."""
    from diffusers import Flux2KleinPipeline

    from cdgs_gen.apps.cli import main
    from cdgs_gen.apps.cli.loading import FAMILIES
    from cdgs_gen.testing.tiny_flux2_components import tiny_flux2_klein_components

    assert FAMILIES["Flux2KleinPipeline"].cls == "CDGSFlux2KleinPanoramaPipeline"
    model = tmp_path / "klein"
    Flux2KleinPipeline(**tiny_flux2_klein_components(default_layers=True)).save_pretrained(model)
    prompts = _write(tmp_path / "p.txt", "a harbour\n")
    out = tmp_path / "out"
    flags = ["--device", "cpu", "--height", "16", "--width", "256"]
    assert main(["panorama", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags]) == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "FlowMatchEulerDiscreteScheduler"
    assert Image.open(out / row["file"]).size == (256, 16)


def test_the_cli_picks_the_flux2_dev_pipeline_from_model_index(tmp_path):
    from diffusers import Flux2Pipeline

    from cdgs_gen.apps.cli import main
    from cdgs_gen.apps.cli.loading import FAMILIES
    from cdgs_gen.testing.tiny_flux2_components import tiny_flux2_components

    assert FAMILIES["Flux2Pipeline"].cls == "CDGSFlux2PanoramaPipeline"
    model = tmp_path / "flux2"
    Flux2Pipeline(**tiny_flux2_components(default_layers=True)).save_pretrained(model)
    prompts = _write(tmp_path / "p.txt", "a harbour\n")
    out = tmp_path / "out"
    flags = ["--device", "cpu", "--height", "16", "--width", "256"]
    assert main(["panorama", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags]) == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert Image.open(out / row["file"]).size == (256, 16)


@pytest.mark.slow  # the tiny HunyuanVideo 1.5 still carries its parent's 2,000 conditioning tokens per call
def test_the_cli_picks_the_hunyuan_video15_pipeline_from_model_index(tmp_path):
    """A saved HunyuanVideo 1.5 folder loads CDGSHunyuanVideo15LongVideoPipeline; no --guidance-scale leaves the
    checkpoint's guider in charge."""
    from diffusers import HunyuanVideo15Pipeline

    from cdgs_gen.apps.cli import main
    from cdgs_gen.apps.cli.loading import FAMILIES
    from cdgs_gen.testing.tiny_qwen_components import tiny_hunyuan_video15_components

    assert FAMILIES["HunyuanVideo15Pipeline"].cls == "CDGSHunyuanVideo15LongVideoPipeline"
    model = tmp_path / "hunyuan"
    HunyuanVideo15Pipeline(**tiny_hunyuan_video15_components()).save_pretrained(model)
    prompts = _write(tmp_path / "p.txt", "a fox\n")
    out = tmp_path / "out"
    flags = ["--device", "cpu", "--height", "16", "--width", "16", "--num-frames", "161"]
    code = main(["video", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags])
    assert code == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "FlowMatchEulerDiscreteScheduler"


def test_the_cli_makes_a_long_wan_video_with_wans_defaults(tmp_path):
    from cdgs_gen.apps.cli import main

    model = _saved_tiny(tmp_path, "wan")
    prompts = _write(tmp_path / "p.txt", "a fox\n")
    out = tmp_path / "out"
    # Wan's window is its native clip, 81 frames (21 latent): 161 frames is three windows
    flags = ["--device", "cpu", "--height", "16", "--width", "16", "--num-frames", "161", "--guidance-scale", "1"]
    code = main(["video", "--prompts", str(prompts), "--out", str(out), "--model", str(model), *FAST, *flags])
    assert code == 0
    row = json.loads((out / "manifest.jsonl").read_text().splitlines()[0])
    assert row["scheduler"] == "UniPCMultistepScheduler"
    import imageio.v3 as iio

    frames = iio.imread(out / row["file"])
    assert frames.shape[0] == 161
    meta = iio.immeta(out / row["file"])
    assert round(meta["fps"]) == 16  # Wan's default
