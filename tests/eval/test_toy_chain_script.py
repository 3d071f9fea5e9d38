import json

from cdgs_gen.eval.benchmarks import toy_chain


def test_toy_chain_script_writes_json_and_plot(tmp_path, capsys):
    out_json, out_png = tmp_path / "toy.json", tmp_path / "toy.png"
    payload = toy_chain.main(
        [
            "--trials",
            "6",
            "--horizons",
            "4",
            "8",
            "--methods",
            "multidiffusion",
            "cdgs",
            "full",
            "cdgs (paper)",
            "--json",
            str(out_json),
            "--plot",
            str(out_png),
        ]
    )
    printed = capsys.readouterr().out
    assert "success rate" in printed and "H=8" in printed
    saved = json.loads(out_json.read_text())
    assert saved == json.loads(json.dumps(payload))
    for method in ("multidiffusion", "cdgs"):
        for h in ("4", "8"):
            r = saved["results"][method][h]
            assert 0.0 <= r["success_rate"] <= 1.0 and r["seconds_per_plan"] > 0
    # the paper's cdgs costs >10x composition alone (population x resampling x pruning); the full search's B=4
    # without resampling, 4-level inversions after every window costs between B and 2B times as much, less the last
    # of the 7 windows: held at both ends (its neighbour's finished value and the goal anchor) it makes no model call;
    # the default searches on 0.3 of the levels and renders best first (2.3x without anchors), and guides the windows
    # that hold the chain's two ends, a fixed price a chain this short feels most: 3.06x at H = 8 (2.6x at H = 20,
    # docs/cost.md)
    md = saved["results"]["multidiffusion"]["8"]["nfe_per_plan"]
    assert saved["results"]["cdgs (paper)"]["8"]["nfe_per_plan"] > 10 * md
    assert 4 * md * 6 / 7 < saved["results"]["full"]["8"]["nfe_per_plan"] < 8 * md
    assert md < saved["results"]["cdgs"]["8"]["nfe_per_plan"] <= 3.1 * md
    assert out_png.stat().st_size > 10_000 and out_png.read_bytes()[:4] == b"\x89PNG"


def test_toy_chain_set_changes_one_rows_config_and_refuses_an_unknown_row(capsys):
    import pytest

    def nfe(*sets):
        args = ["--trials", "2", "--horizons", "6", "--methods", "short", "--plot", "", "--set", *sets]
        payload = toy_chain.main(args)
        return payload, payload["results"]["short"]["6"]["nfe_per_plan"]

    preset, four = nfe()
    assert preset["settings"]["methods"]["short"] == {"preset": "short_search"}
    changed, two = nfe("short:num_candidates=2")
    assert changed["settings"]["methods"]["short"]["num_candidates"] == 2
    assert two < four  # half the population searches: fewer window evaluations per plan
    with pytest.raises(SystemExit):
        toy_chain.main(["--trials", "2", "--horizons", "6", "--set", "nope:num_candidates=2"])
    assert "row one of" in capsys.readouterr().err
