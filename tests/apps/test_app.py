"""The web page (``cdgs-gen app``): its functions without a browser, and the real page in headless Chromium."""

from __future__ import annotations

import shutil
import sys

import pytest

gr = pytest.importorskip("gradio", reason="the app's tests need the app extra: pip install 'cdgs-gen[app]'")

from helpers import free_port  # noqa: E402

from cdgs_gen.apps import app, cli  # noqa: E402


@pytest.fixture(scope="module")
def models():
    return app.Models()  # the demo models, offline


def test_a_panorama_comes_with_previews_a_file_a_manifest_line_and_the_search(models, tmp_path):
    seen, progress, pruned = [], [], []
    run = app.generate(
        models,
        app.Settings(kind="panorama", steps=8, num_candidates=4, preview_every=2),
        tmp_path,
        on_preview=lambda i, images: seen.append((i, len(images), images[0].size)),
        on_progress=lambda done, total: progress.append((done, total)),
        on_prune=lambda record: pruned.append((len(seen), record)),
    )
    assert run.file.exists() and run.file.suffix == ".png"
    assert run.output.size == (512, 64)
    # the sequential composition reports after each of its 7 windows: previews at windows 2, 4, 6 and the last one
    # (the strip's right end is filled once the last window is done), every candidate
    assert [s[0] for s in seen] == [2, 4, 6, 7] and all(n == 4 and size == (512, 64) for _, n, size in seen)
    assert run.sequential and run.steps == 8
    assert progress[-1][0] == progress[-1][1]  # the page's bar reaches its end
    line = run.manifest
    assert line["nfe_total"] == sum(line["nfe"].values()) > 0 and line["file"] == run.file.name
    assert line["method"] == "cdgs" and line["scores"] is not None
    # the chart shows every candidate at every prune, the pruned ones hollow
    prunes = [r for r in run.history if r.pruned]
    assert prunes and [r for _, r in pruned] == prunes  # every prune reported while the search ran
    assert pruned[0][0] < len(seen)  # ... before the last preview, not after the run
    # prunes are labelled by the window they follow (the history counts window-steps: window 1 ends at step 7)
    line = app.prune_line(prunes[0], run.steps, run.sequential)
    assert prunes[0].step == 7 and line.startswith("after window 1: ")
    assert line.count("**") == 2 * len(set(prunes[0].survivors))
    figure = app.score_chart(run.history, run.steps, run.sequential)
    points = sum(len(c.get_offsets()) for c in figure.axes[0].collections)
    assert points == sum(len(r.scores[0]) for r in prunes)
    # each candidate relative to the best of its prune: 0 is the best, the gaps are what is plotted
    offsets = [tuple(p) for c in figure.axes[0].collections for p in c.get_offsets()]
    for w, r in enumerate(prunes, 1):
        ys = sorted(y for x, y in offsets if x == prunes[w - 1].step // run.steps + 1)
        assert ys[0] == 0.0 and ys == sorted(s - min(r.scores[0]) for s in r.scores[0])
    assert figure.axes[0].get_xlabel() == "window (pruned after it)"
    hollow = sum(
        1 for c in figure.axes[0].collections if len(c.get_facecolors()) == 0 or c.get_facecolors()[0][3] == 0
    )
    assert hollow == sum(len(r.scores[0]) - len(set(r.survivors)) for r in prunes)
    # under the result: its windows, which candidate came back and why, and the done line against multidiffusion
    # (7 windows of 128 px at stride 64; multidiffusion evaluates each window once a step: 7 x 8)
    assert run.spans == [(64 * j, 64 * j + 127) for j in range(7)]
    assert run.multidiffusion == 7 * 8 and run.population == 4
    lines = run.lines().split("\n\n")
    assert lines[0] == "7 windows (px): 0-127, 64-191, 128-255, 192-319, 256-383, 320-447, 384-511"
    score = run.manifest["scores"][0]
    # 8 steps: the short schedule's default (cdgs_gen.few_steps) renders the winner alone, ranked by its prunes
    assert (
        lines[1]
        == f"Returned: the best of the 4 final candidates by the curvature of its prunes, {score:.3f} (lower is "
        "better)."
    )
    total = run.manifest["nfe_total"]
    assert lines[2] == (
        f"Done in {run.manifest['seconds']:.1f} s: {total} window evaluations, {total / 56:.2f}x multidiffusion's 56 "
        "on this window plan."
    )


def test_the_result_is_shown_pixel_for_pixel_at_a_visible_size_with_its_windows_marked_on_request():
    import numpy as np
    import PIL.Image

    rng = np.random.default_rng(0)
    image = PIL.Image.fromarray(rng.integers(0, 256, (64, 512, 3), dtype=np.uint8))
    shown = app.shown_size(image)
    assert shown.size == (2048, 256)  # 4 x: the smallest whole factor that reaches 256 px
    assert np.array_equal(np.asarray(shown)[::4, ::4], np.asarray(image))  # each pixel a 4 x 4 block
    tall = PIL.Image.new("RGB", (600, 300))
    assert app.shown_size(tall) is tall
    spans = [(0, 127), (64, 191)]
    marked = np.asarray(app.window_borders(shown, spans, scale=4)).astype(int)
    plain = np.asarray(shown).astype(int)
    changed = sorted(set(np.nonzero((marked != plain).any(axis=(0, 2)))[0].tolist()))
    edges = {0, 128 * 4 - 1, 64 * 4, 192 * 4 - 1}  # each window's first and last shown column
    assert set(changed) <= edges and len(changed) >= 3  # a random pixel may already be the line's colour
    assert (marked[:, 10] == plain[:, 10]).all()  # the picture itself is untouched between the lines


def test_a_video_comes_as_an_mp4_and_methods_compare_on_one_seed(models, tmp_path):
    run = app.generate(models, app.Settings(kind="video", steps=8, num_frames=29), tmp_path)
    assert run.file.suffix == ".mp4" and run.file.stat().st_size > 0 and len(run.output) == 29
    runs = app.compare(models, app.Settings(kind="panorama", steps=8), ["multidiffusion", "cdgs"], tmp_path)
    assert [r.method for r in runs] == ["multidiffusion", "cdgs"]
    table = app.compare_table(runs)
    for r in runs:  # each method's own NFE and seconds, side by side
        assert f"| {r.method} | {r.manifest['nfe_total']} |" in table
    assert runs[0].manifest["nfe_total"] < runs[1].manifest["nfe_total"]  # one candidate against a population
    # Compare names each picture in its caption and writes nothing on it: the pictures are the runs' own, enlarged
    _, compare_page = app.page_handlers(models, tmp_path)
    gallery, _ = compare_page("panorama", "a wide landscape panorama", ["multidiffusion", "cdgs"], 0, 8)
    import numpy as np

    assert [caption for _, caption in gallery] == ["multidiffusion", "cdgs"]
    for (picture, _), run in zip(gallery, runs):
        assert np.array_equal(np.asarray(picture)[::4, ::4], np.asarray(run.output))


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(width=500), "divisible by 8"),
        (dict(prompt="  "), "prompt.? is empty"),
        (dict(elite_fraction=1.5), "elite_fraction"),
        (dict(seed=-1), "seed.? must be an int >= 0"),
    ],
)
def test_bad_input_is_a_message_on_the_page_not_a_traceback(models, tmp_path, changes, match):
    with pytest.raises(ValueError, match=match):
        app.generate(models, app.Settings(kind="panorama", steps=8, **changes), tmp_path)
    generate, compare = app.page_handlers(models, tmp_path)
    s = app.Settings(**changes)
    values = [s.prompt, s.method, s.seed, 8, 4, s.elite_fraction or 0.4, 1, s.width, s.height]
    updates = generate("panorama", *values, progress=lambda *a, **k: None)
    with pytest.raises(gr.Error, match=match) as raised:
        shown = list(next(updates))  # before the error: every output and the log cleared
        assert shown == [None, None, None, None, None, "", "", None]
        next(updates)
    assert "`" not in str(raised.value)  # plain text: the page's badge shows backticks literally
    with pytest.raises(gr.Error, match="pick at least one method"):
        compare("panorama", "a landscape", [], 0, 8)


def test_the_page_queues_requests_one_at_a_time(models, tmp_path):
    page = app.build(models, tmp_path)
    assert page._queue.default_concurrency_limit == 1  # a second request waits while one runs


def test_cdgs_gen_app_without_gradio_says_how_to_install_it(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "gradio", None)  # import gradio now raises ImportError
    assert cli.main(["app", "--port", "0"]) == 2
    assert 'pip install "cdgs-gen[app]"' in capsys.readouterr().err


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.mark.slow  # a real browser
@pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER),
    reason="no system browser: apt-get install chromium chromium-driver (.ci/run does)",
)
def test_the_real_page_in_headless_chromium(models, tmp_path):
    webdriver = pytest.importorskip("selenium.webdriver", reason="pip install selenium (in the test extra)")
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    port = free_port()
    page = app.build(models, tmp_path / "out")
    page.launch(server_name="127.0.0.1", server_port=port, prevent_thread_lock=True, quiet=True)
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1400,1800"):
        options.add_argument(flag)
    browser = webdriver.Chrome(service=webdriver.ChromeService(executable_path=CHROMEDRIVER), options=options)
    try:
        browser.get(f"http://127.0.0.1:{port}/")
        wait = WebDriverWait(browser, 120)
        box = wait.until(ec.element_to_be_clickable((By.CSS_SELECTOR, "#panorama-prompt textarea")))
        box.clear()
        box.send_keys("a desert panorama at sunset")
        browser.find_element(By.CSS_SELECTOR, "#panorama-generate").click()
        image = wait.until(ec.visibility_of_element_located((By.CSS_SELECTOR, "#panorama-result img")))
        wait.until(lambda b: b.execute_script("return arguments[0].naturalWidth", image) > 0)
        chart = wait.until(ec.visibility_of_element_located((By.CSS_SELECTOR, "#panorama-chart img")))
        log = browser.find_element(By.CSS_SELECTOR, "#panorama-prunes").text
        assert "survive" in log  # the search log: every prune's scores
        strip = browser.find_element(By.CSS_SELECTOR, "#panorama-previews img")
        assert browser.execute_script("return arguments[0].naturalHeight", strip) == 4 * 64 + 3 * 2  # 4 candidates
        wait.until(lambda b: b.execute_script("return arguments[0].naturalWidth", chart) > 0)
        width = browser.execute_script("return arguments[0].naturalWidth", image)
        assert width == 4 * 512  # the 512 x 64 panorama, enlarged 4 x pixel for pixel
        # shown across the page: a person sees it (the 64-px original in a half column was about 80 px high)
        assert browser.execute_script("return arguments[0].getBoundingClientRect().height", image) >= 128
        status = wait.until(ec.visibility_of_element_located((By.CSS_SELECTOR, "#panorama-status")))
        assert "7 windows (px)" in status.text and "Returned: the best of the 4" in status.text
        assert "Done in" in status.text and "multidiffusion's" in status.text
        before = image.get_attribute("src")
        browser.find_element(By.CSS_SELECTOR, "#panorama-borders input").click()
        wait.until(lambda b: b.find_element(By.CSS_SELECTOR, "#panorama-result img").get_attribute("src") != before)
        shot = tmp_path / "app.png"
        browser.save_screenshot(str(shot))
        assert shot.stat().st_size > 10_000
    finally:
        browser.quit()
        page.close()


def test_the_page_starts_from_the_model_familys_defaults(tmp_path):
    """A FLUX checkpoint opens the panorama tab at 1024x4096 and 28 steps, a Wan one the video tab at 321 frames (and
    its videos are written at 16 fps); the demo keeps its own; read from model_index.json, no weights loaded."""
    import json

    from cdgs_gen.apps.app import Models

    for name, cls in (("flux", "FluxPipeline"), ("wan", "WanPipeline")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "model_index.json").write_text(json.dumps({"_class_name": cls}))
    models = Models(panorama=str(tmp_path / "flux"), video=str(tmp_path / "wan"))
    flux, wan = models.defaults("panorama"), models.defaults("video")
    assert (flux["width"], flux["height"], flux["num_inference_steps"]) == (4096, 1024, 28)
    assert (wan["num_frames"], wan["fps"]) == (321, 16)
    assert Models().defaults("panorama")["width"] == 512
