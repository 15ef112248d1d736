"""The build's HTML report, opened in a real headless Chromium (Debian's package, driven by
playwright): no console errors, the WebGL explorer shows a face, a slider changes it, every
image loads."""

import shutil

import cv2
import numpy as np
import pytest

from mmbuild.build import BuildConfig, build
from mmbuild.cli import main
from mmbuild.datasets.folders import write_synthetic
from mmbuild.io.scans import discover_scans

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    write_synthetic(root / "scans", n=4, n_vertices=3000, seed=2, quiet=True)
    cfg = BuildConfig.from_dict({"uv.size": 128, "template.spacing": 2.0, "flow.rounds": 1})
    build(discover_scans(root / "scans"), root / "out", cfg)
    return root / "out"


def test_every_build_writes_a_report_that_needs_no_network(built):
    page = built / "report" / "index.html"
    text = page.read_text()
    assert (built / "report" / "model.js").is_file() and (built / "report" / "explorer.js").is_file()
    assert "http://" not in text and "https://" not in text  # nothing from a CDN
    for name in ("face_000", "face_003"):
        assert f"scans/{name}.residual.png" in text and f"scans/{name}.aligned.png" in text
    assert "renders/mean.png" in text and "Stage timings" in text and "Configuration" in text


def test_report_command_rewrites_it(built, tmp_path, capsys):
    assert main(["report", str(built), "-o", str(tmp_path / "r"), "-q"]) == 0
    assert (tmp_path / "r" / "index.html").is_file() and "report" in capsys.readouterr().out


def _canvas(page) -> np.ndarray:
    png = page.locator("#explorer").screenshot()
    return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(np.float64) / 255.0


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian: apt-get install chromium)")
def test_the_explorer_shows_the_face_and_its_sliders_move_it(built, tmp_path):
    sync_playwright = pytest.importorskip("playwright.sync_api").sync_playwright
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        try:
            page = browser.new_page(viewport={"width": 1100, "height": 900})
            errors = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto((built / "report" / "index.html").as_uri())
            page.wait_for_function("window.mmbuildExplorer !== undefined", timeout=60000)
            assert page.evaluate("window.mmbuildExplorer.ready"), page.inner_text("#explorer-status")
            before = _canvas(page)
            page.screenshot(path=str(tmp_path / "report.png"))
            h, w = before.shape[:2]
            centre = before[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
            assert (centre.min(axis=2) < 0.9).mean() > 0.9  # the face covers the middle (background white)
            assert centre.std() > 0.02  # shaded and coloured, not a flat fill
            page.evaluate("""() => { const s = document.querySelector('input[data-kind="shape"][data-index="0"]');
                                     s.value = 3; s.dispatchEvent(new Event('input')); }""")
            after = _canvas(page)
            assert np.abs(after - before).max(axis=2).mean() > 0.01  # the face changed
            page.click("#reset")
            np.testing.assert_allclose(_canvas(page), before, atol=2 / 255)
            images = page.evaluate("Array.from(document.images).map(i => [i.getAttribute('src'), "
                                   "i.complete && i.naturalWidth > 0])")
            assert images and all(ok for _, ok in images), [s for s, ok in images if not ok]
            assert not errors, errors
        finally:
            browser.close()
