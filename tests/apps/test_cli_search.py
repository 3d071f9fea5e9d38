"""``cdgs-gen --preset`` / ``--search`` (and a jsonl line's ``search``): every CDGSConfig field from the command line,
resolved as the pipelines resolve it, refused when it cannot act, recorded in the manifest and the item's key."""

from __future__ import annotations

import json
from pathlib import Path

from cdgs_gen import CDGSConfig, resolve_search
from cdgs_gen.apps import cli

FAST = ["--steps", "4", "--device", "cpu"]


def _run(tmp_path: Path, *flags: str, prompts: str = "a wide landscape panorama\n", name: str = "p.txt") -> int:
    path = tmp_path / name
    path.write_text(prompts)
    return cli.main(["panorama", "--prompts", str(path), "--out", str(tmp_path / "out"), *FAST, *flags])


def _rows(tmp_path: Path) -> list[dict]:
    return [json.loads(line) for line in (tmp_path / "out" / "manifest.jsonl").read_text().splitlines()]


def test_a_preset_and_search_fields_run_and_are_recorded(tmp_path, capsys):
    assert (
        _run(tmp_path, "--preset", "paper_panorama", "--search", "num_candidates=2", "--search", "max_resample=2") == 0
    )
    (row,) = _rows(tmp_path)
    expected = CDGSConfig.paper_panorama(num_candidates=2, max_resample=2)
    assert row["arguments"]["search"]["composition"] == "overlap" and row["arguments"]["search"]["num_candidates"] == 2
    assert row["method"] == "cdgs" and row["arguments"]["num_candidates"] == expected.population == 2
    assert row["nfe"]["prune"] > 0  # the paper's parallel search pruned
    capsys.readouterr()
    # the same folder with another search: the key changed, so the rerun is refused before any work
    assert _run(tmp_path, "--preset", "paper_panorama", "--search", "num_candidates=3") == 2
    assert "made with other generation arguments" in capsys.readouterr().err
    assert len(_rows(tmp_path)) == 1


def test_a_search_field_that_cannot_act_is_refused_naming_what_would(tmp_path, capsys):
    assert _run(tmp_path, "--search", "exploration_end=0.1") == 2
    err = capsys.readouterr().err
    assert "--search exploration_end=0.1 has no effect" in err and "composition='overlap'" in err
    assert not (tmp_path / "out").exists()  # refused before the output folder is made
    assert _run(tmp_path, "--search", "windowz=3") == 2
    assert "no field 'windowz'" in capsys.readouterr().err


def test_without_method_the_search_decides_and_a_baseline_costs_one_candidate(tmp_path):
    assert _run(tmp_path, "--search", 'method="multidiffusion"') == 0
    (row,) = _rows(tmp_path)
    assert row["method"] == "multidiffusion" and row["arguments"]["num_candidates"] == 1
    assert resolve_search(None, method="multidiffusion").config.population == 1


def test_a_jsonl_line_adds_its_search_fields_on_top_of_the_flags(tmp_path):
    line = json.dumps({"prompt": "a wide landscape panorama", "search": {"num_candidates": 2}})
    assert _run(tmp_path, "--search", "composition=overlap", prompts=line + "\n", name="p.jsonl") == 0
    (row,) = _rows(tmp_path)
    assert row["arguments"]["search"] == {"num_candidates": 2, "composition": "overlap"}
    assert row["arguments"]["num_candidates"] == 2
