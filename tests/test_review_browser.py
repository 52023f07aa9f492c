"""The review page in a real headless Chromium (Debian's chromium + chromium-driver, driven by
selenium): it opens offline from file://, every image loads, a click on a column header sorts.

Skips only where Chromium or its driver is not installed; `.ci/run` installs both, so CI runs it."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER),
                                reason="Chromium not installed (apt-get install -y chromium chromium-driver; .ci/run installs them)")


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
                 "--proxy-server=http://127.0.0.1:9", "--proxy-bypass-list=<-loopback>"):  # any http(s) fetch fails: offline
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)  # given paths: selenium looks nothing up online
    yield driver
    driver.quit()


def _page(data, out):
    """A review page over the toy scenes: per scene one label deleted (a 'missing' item), one shifted
    by 1.5 m (misplaced) and one without any detection (unsupported)."""
    from ss3dctl.engine.shards import list_shards
    from ss3dctl.mining.evidence import weigh_items
    from ss3dctl.steps.review import Dets, Labels, ReviewConfig, items_table, rank_rows, review_scene
    from ss3dctl.tables.dataset import read_boxes, read_scenes
    from ss3dctl.viz.review_page import write_page

    config = ReviewConfig(ranking="score", min_score=0.0)
    boxes = read_boxes(data)
    rows = []
    shards = list_shards(data, "scenes")
    for scene in read_scenes(shards[0]):
        at = np.flatnonzero(boxes.scene_id == scene.scene_id)
        if len(at) < 4:
            continue
        b, cls = boxes.boxes[at].astype(np.float64), np.asarray(boxes.label[at], object)
        drawn = b.copy()
        drawn[1, :2] += 1.5
        keep = np.array([k != 0 for k in range(len(at))])
        labels = Labels(drawn[keep], cls[keep], np.ones(keep.sum(), bool), boxes.num_points[at][keep],
                        np.array(["ground_truth"] * keep.sum(), object), np.array([str(k) for k in np.flatnonzero(keep)], object))
        det_rows = [k for k in range(len(at)) if k != 2]
        dets = Dets(b[det_rows], cls[det_rows], np.linspace(0.9, 0.5, len(det_rows)))
        items, _ = weigh_items(review_scene(labels, dets, config), labels, dets, scene.points, None, config)
        rows += items_table(scene.scene_id, items, labels, dets, False).to_pylist()
    table = rank_rows(rows)
    assert {"missing", "misplaced", "unsupported"} <= set(table.column("reason").to_pylist())
    write_page(out, table, shards, total=table.num_rows)
    return table


def _column(driver, title):
    heads = [th.text for th in driver.find_elements("css selector", "thead th")]
    return heads.index(title)


def _values(driver, col):
    return driver.execute_script(f"return Array.from(document.querySelectorAll('tbody tr')).map(r => r.cells[{col}].dataset.v)")


def test_page_opens_offline_loads_every_image_and_sorts(browser, toy_data_dir, tmp_path):
    out = tmp_path / "rev"
    table = _page(toy_data_dir, out)
    browser.get((out / "index.html").as_uri())
    ids = [tr.get_attribute("id") for tr in browser.find_elements("css selector", "tbody tr")]
    assert ids == table.column("item_id").to_pylist()
    images = browser.execute_script("return Array.from(document.images).map(i => [i.src, i.complete, i.naturalWidth])")
    assert len(images) == table.num_rows
    assert all(src.startswith("file://") and complete and width > 0 for src, complete, width in images), images
    linked = browser.execute_script("return Array.from(document.querySelectorAll('[src], [href]')).map(e => e.src || e.href)")
    assert linked and all(url.startswith("file://") for url in linked)  # nothing from elsewhere (and the proxy flag blocks it)

    points = _column(browser, "points")
    shown = _values(browser, points)
    assert all(v != "" for v in shown)  # a count for every item, 'missing' ones included
    assert [int(v) for v in shown] == table.column("points").to_pylist()
    browser.find_elements("css selector", "thead th")[points].click()
    ascending = [int(v) for v in _values(browser, points)]
    assert ascending == sorted(ascending) and ascending != [int(v) for v in shown]
    browser.find_elements("css selector", "thead th")[points].click()
    assert [int(v) for v in _values(browser, points)] == sorted(ascending, reverse=True)

    det_points = _column(browser, "det. points")  # empty cells (no detection) sort last either way
    browser.find_elements("css selector", "thead th")[det_points].click()
    values = _values(browser, det_points)
    filled = [int(v) for v in values if v != ""]
    assert "" in values and values[len(filled):] == [""] * (len(values) - len(filled)) and filled == sorted(filled)
    reason = _column(browser, "reason")
    browser.find_elements("css selector", "thead th")[reason].click()
    reasons = _values(browser, reason)
    assert reasons == sorted(reasons)
    assert sorted(tr.get_attribute("id") for tr in browser.find_elements("css selector", "tbody tr")) == sorted(ids)  # rows kept
