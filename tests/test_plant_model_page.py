"""The capture page's 3-D view of the plant model, in Debian's headless chromium: the WebGL canvas
draws the model (non-background pixels), switching the colouring (RGB, NDVI, a band) changes the
pixels, dragging rotates it, and the browser logs no error. Also the model API's answers."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from model_fixtures import two_leaves
from plantfuse_station.monitor_config import WebConfig
from plantfuse_station.monitor.web import WebServer
from processing.export import ply_sidecar_path, write_ply
from processing.gltf import glb_bytes, write_glb
from processing.plant_model import model_from_clouds, viewer_mesh

CID = "cap-model-01"


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    out = tmp_path_factory.mktemp("captures")
    (out / f"{CID}.mcap").write_bytes(b"")  # the catalogue lists captures by their MCAP
    prod = out / CID
    prod.mkdir()
    model = model_from_clouds([two_leaves()])
    write_ply(
        prod / "plant_model.ply", model.as_cloud(), model.scalars(), model.rgb, faces=model.faces
    )
    view = viewer_mesh(model)
    write_glb(
        prod / "plant_model.glb",
        glb_bytes(
            view.vertices_mm,
            view.faces,
            view.normals,
            view.rgb,
            {"_SOURCE_VERTEX": view.source.astype(np.float32)},
        ),
    )
    (prod / "products.json").write_text(json.dumps({"errors": {}, "metrics": {}}))
    assert ply_sidecar_path(prod / "plant_model.ply").exists()
    web = WebServer(WebConfig(port=0), out_dir=out)
    web.start_thread()
    yield web, model
    web.stop_thread()


def _url(web, path: str) -> str:
    return f"http://127.0.0.1:{web.port}{path}"


def _get(url: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_model_api_describes_the_model_and_gives_one_value_per_vertex(site) -> None:
    web, model = site
    code, body = _get(_url(web, f"/api/captures/{CID}/model"))
    assert code == 200
    info = json.loads(body)
    assert info["vertices"] == len(model) and info["faces"] == len(model.faces)
    assert info["fields"] == ["ndvi"] and len(info["wavelengths_nm"]) == 12
    assert _get(_url(web, info["glb"]))[0] == 200
    code, raw = _get(_url(web, f"/api/captures/{CID}/model/values?band=7"))
    assert code == 200
    np.testing.assert_array_equal(np.frombuffer(raw, "<f4"), model.spectra[:, 7])
    code, raw = _get(_url(web, f"/api/captures/{CID}/model/values?field=ndvi"))
    np.testing.assert_allclose(np.frombuffer(raw, "<f4"), model.ndvi)
    code, body = _get(_url(web, f"/api/captures/{CID}/model/values?band=12"))
    assert code == 400 and "outside 0..11" in json.loads(body)["error"]
    code, body = _get(_url(web, f"/api/captures/{CID}/model/values?field=height"))
    assert code == 400 and "'height'" in json.loads(body)["error"]
    assert _get(_url(web, "/api/captures/nope/model"))[0] == 404
    code, js = _get(_url(web, "/static/model_view.js"))
    assert code == 200 and b'getContext("webgl"' in js


def _pixels(browser) -> np.ndarray:
    data = browser.execute_script(
        "var c = document.getElementById('model-view');"
        "var t = document.createElement('canvas'); t.width = c.width; t.height = c.height;"
        "var g = t.getContext('2d'); g.drawImage(c, 0, 0);"
        "return Array.from(g.getImageData(0, 0, t.width, t.height).data);"
    )
    w, h = browser.execute_script(
        "var c = document.getElementById('model-view'); return [c.width, c.height];"
    )
    return np.asarray(data, np.uint8).reshape(h, w, 4)[..., :3]


def _wait_ready(browser, colouring: str) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < 30:
        s = browser.execute_script("return window.plantModelView || null")
        if s and s.get("error"):
            raise AssertionError(s["error"])
        if s and s["ready"] and s["colouring"] == colouring:
            return
        time.sleep(0.1)
    raise AssertionError(f"the 3-D view did not get ready with {colouring!r}: {s}")


def test_capture_page_draws_the_model_and_recolours_it(site, browser) -> None:
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.support.ui import Select

    web, _ = site
    browser.get_log("browser")  # what earlier pages logged is not this page's
    browser.get(_url(web, f"/captures/{CID}"))
    _wait_ready(browser, "rgb")
    background = np.array([245, 245, 245])  # clearColor 0.96
    rgb = _pixels(browser)
    drawn = np.any(np.abs(rgb.astype(int) - background) > 3, axis=-1)
    assert drawn.mean() > 0.05, drawn.mean()  # the plant fills part of the view
    select = Select(browser.find_element("id", "model-colour"))
    assert [o.get_attribute("value") for o in select.options][:3] == ["rgb", "ndvi", "band:0"]
    select.select_by_value("ndvi")
    _wait_ready(browser, "ndvi")
    ndvi = _pixels(browser)
    assert np.abs(ndvi.astype(int) - rgb.astype(int)).sum(-1)[drawn].mean() > 20
    assert "NDVI" in browser.find_element("id", "model-note").text
    select.select_by_value("band:10")
    _wait_ready(browser, "band:10")
    band = _pixels(browser)
    assert np.abs(band.astype(int) - ndvi.astype(int)).sum(-1)[drawn].mean() > 20
    assert "band 10" in browser.find_element("id", "model-note").text
    # dragging turns the model: other pixels are drawn
    draws = browser.execute_script("return window.plantModelView.draws")
    canvas = browser.find_element("id", "model-view")
    ActionChains(browser).move_to_element(canvas).click_and_hold().move_by_offset(
        120, 40
    ).release().perform()
    t0 = time.monotonic()
    while browser.execute_script("return window.plantModelView.draws") == draws:
        assert time.monotonic() - t0 < 10, "no redraw after the drag"
        time.sleep(0.05)
    turned = _pixels(browser)
    assert np.any(turned != band)
    errors = [  # the pages have no favicon (the browser asks for one by itself)
        e
        for e in browser.get_log("browser")
        if e["level"] == "SEVERE" and "/favicon.ico" not in e["message"]
    ]
    assert errors == [], errors
