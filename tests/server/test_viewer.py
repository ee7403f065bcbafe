"""The web viewer (``/viewer``) in a real headless Chromium against a real CPU ``omgs-server``.

One server for the module, configured with a tiny random CLIP (so text queries can answer); one session overrides
the encoder to ``none``, the CPU default, so its text queries get the 409. The synthetic scene is streamed through
the SDK while the viewer watches. Asserted is what a person sees: the session in the list, the trajectory drawn with
as many poses as the server's ``/trajectory`` has, the latest frame and a render of the requested size, a click
giving a mask and a count above zero, the 409 reason for a text query, a text query that answers (relevancy and
mask) with the model, and no API key in any URL the page requested. Screenshots go to ``test-artifacts/viewer/``.
"""

from __future__ import annotations

import threading

import httpx
import pytest
from omgs_client import FrameStreamer, OmgsClient

from .live_server import ServerProcess
from .viewer_browser import ARTIFACTS, chromium_path, launch

KEY = "viewer-test-key-5b1f"
W, H, N = 160, 120, 30
CHEAP = {"mapping": {"iterations_per_keyframe": 2, "final_iterations": 2, "pixel_stride": 4},
         "semantics": {"sample_pixels": 256}}
# the mean grey level of an <img> as the page shows it
MEAN_GREY = """(sel) => {
    const im = document.querySelector(sel), c = document.createElement('canvas');
    c.width = im.naturalWidth; c.height = im.naturalHeight;
    const x = c.getContext('2d'); x.drawImage(im, 0, 0);
    const d = x.getImageData(0, 0, c.width, c.height).data;
    let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i] + d[i + 1] + d[i + 2];
    return s / (d.length / 4) / 3; }"""
NO_TEXT_MODEL = {**CHEAP, "semantics": {**CHEAP["semantics"], "encoder": "none"}}


@pytest.fixture(scope="module")
def scene():
    from omgs_engine.datasets.synthetic import render_sequence

    seq = render_sequence(0, frames=N, width=W, height=H)
    frames = [(f.image, f.timestamp) for f in seq]
    k = seq.intrinsics
    return frames, {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width, "height": k.height}


@pytest.fixture(scope="module")
def server(tmp_path_factory, make_tiny_clip):
    chromium_path()  # skip (or fail under CI) before paying for a server
    d = tmp_path_factory.mktemp("viewer")
    clip = make_tiny_clip(d / "clip")
    cfg = d / "engine.yaml"
    cfg.write_text(f"semantics:\n  encoder: clip\n  encoder_path: {clip}\n")
    srv = ServerProcess(d / "data", KEY, env={"OMGS_ENGINE_CONFIG": str(cfg), "OMGS_FSYNC": "false"})
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    pw, ctx = launch(tmp_path_factory.mktemp("chromium-profile"))
    yield ctx
    ctx.close()
    pw.stop()


@pytest.fixture
def page(browser, server):
    """A fresh page that records every URL it requests (and every console error)."""
    pg = browser.new_page()
    pg.urls, pg.errors = [], []
    pg.on("request", lambda r: pg.urls.append(r.url))
    # HTTP errors the viewer handles (401 before the key, 409) are logged by the browser too: not script errors
    pg.on("console", lambda m: pg.errors.append(m.text)
          if m.type == "error" and not m.text.startswith("Failed to load resource") else None)
    pg.on("pageerror", lambda e: pg.errors.append(str(e)))
    yield pg
    pg.close()


def _stream(server: ServerProcess, sid: str, frames) -> None:
    with FrameStreamer(f"{server.ws_url}/v1/sessions/{sid}/stream", api_key=KEY) as st:
        for image, ts in frames:
            st.send(image, ts)
        st.end(timeout=300)


def _open(page, server: ServerProcess, sid: str) -> None:
    """Open the viewer, give the key in its dialog, pick the session."""
    page.goto(server.url + "/viewer")
    page.wait_for_selector("#key-dialog[open]", timeout=10_000)
    page.fill("#key-input", KEY)
    page.click("#key-ok")
    row = page.wait_for_selector(f'tr[data-session-id="{sid}"]', timeout=10_000)
    row.click()
    page.wait_for_selector("#session-panel:not([hidden])")


def _poses(server: ServerProcess, sid: str) -> int:
    r = httpx.get(f"{server.url}/v1/sessions/{sid}/trajectory", headers=server.headers, timeout=30)
    return len(r.text.strip().splitlines())


def _no_key_in_urls(page, server: ServerProcess) -> None:
    """No URL the page requested holds the key, and every one is on this server (or the page's own blob/data)."""
    assert page.urls, "the page requested nothing?"
    leaked = [u for u in page.urls if KEY in u or "token=" in u]
    assert not leaked, leaked
    elsewhere = [u for u in page.urls if not u.startswith((server.url + "/", "blob:", "data:"))]
    assert not elsewhere, elsewhere


def test_live_view_point_query_and_text_409(page, server, scene):
    frames, K = scene
    with OmgsClient(server.url, api_key=KEY) as c:
        sid = c.create_session(name="viewer-live", intrinsics=K, config=NO_TEXT_MODEL).session_id
    _open(page, server, sid)
    page.wait_for_function("document.querySelector('#st-events').textContent === 'events: open'", timeout=10_000)
    assert page.inner_text("#session-title").startswith("viewer-live")

    # stream while the viewer (and an SDK listener) watch: the poses arrive as events
    events: list = []

    def listen():
        with OmgsClient(server.url, api_key=KEY) as c:
            for ev in c.events(sid):
                events.append(ev)
                if ev.type == "status" and ev.frames_received >= N:
                    return

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    t = threading.Thread(target=_stream, args=(server, sid, frames))
    t.start()
    page.wait_for_function("Number(document.querySelector('#traj-top').dataset.poses || 0) >= 5", timeout=120_000)
    t.join(timeout=300)
    assert not t.is_alive()
    n = _poses(server, sid)
    assert n >= N // 2
    listener.join(10)
    kinds = {ev.type for ev in events}
    assert kinds == {"pose", "keyframe", "status"}, kinds
    seqs = [ev.seq for ev in events if ev.type == "pose"]
    assert seqs == sorted(set(seqs)) and seqs[-1] == N - 1
    page.wait_for_function(f"document.querySelector('#traj-top').dataset.poses === '{n}' && "
                           f"document.querySelector('#traj-3d').dataset.poses === '{n}'", timeout=15_000)
    assert int(page.get_attribute("#traj-3d", "data-keyframes")) >= 1
    assert page.inner_text("#st-tracking") in ("tracking", "relocalized")
    assert float(page.inner_text("#st-fps")) >= 0
    # the latest frame, and a render from its pose beside it
    page.wait_for_function(f"document.querySelector('#latest-frame').naturalWidth === {W} && "
                           "document.querySelector('#latest-render').naturalWidth > 0", timeout=15_000)

    with OmgsClient(server.url, api_key=KEY) as c:
        c.finalize(sid, timeout=300)
    # the free camera starts at the latest pose: a full-size render once it is still
    shown = page.evaluate("Number(document.querySelector('#view-image').dataset.renders || 0)")
    page.click("#to-latest")
    page.wait_for_function(f"Number(document.querySelector('#view-image').dataset.renders) > {shown} && "
                           "document.querySelector('#view-image').dataset.full === '1'", timeout=30_000)
    size = page.evaluate("[document.querySelector('#view-image').naturalWidth, "
                         "document.querySelector('#view-image').naturalHeight]")
    assert size == [W, H]
    mean = page.evaluate(MEAN_GREY, "#view-image")
    assert mean > 20, f"the render of the latest pose is (nearly) black: mean {mean:.1f}"
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / "live.png"), full_page=True)

    # a click on the view: a point query at the chosen (coarsest) scale level
    page.select_option("#scale", "3")
    box = page.locator("#view").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_selector("#ask-count", timeout=30_000)
    assert int(page.get_attribute("#ask-count", "data-count")) > 0
    assert int(page.get_attribute("#view-overlay", "data-mask-pixels")) > 0
    assert "3D box: (" in page.inner_text("#ask-result")
    page.screenshot(path=str(ARTIFACTS / "point-query.png"), full_page=True)
    # a tap on a touch screen asks the same (pointer events: mouse and touch alike)
    page.evaluate("document.querySelector('#ask-result').textContent = ''")
    page.touchscreen.tap(box["x"] + box["width"] / 3, box["y"] + box["height"] / 2)
    page.wait_for_selector("#ask-count", timeout=30_000)
    assert "point (53, 60)" in page.inner_text("#ask-result")

    # moving the camera: a smaller render first, then full size when still
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    for i in range(1, 6):
        page.mouse.move(box["x"] + box["width"] / 2 + 8 * i, box["y"] + box["height"] / 2 + 2 * i)
    page.wait_for_function("document.querySelector('#view-image').dataset.full === '0'", timeout=30_000)
    assert page.evaluate("document.querySelector('#view-image').naturalWidth") == W // 4
    page.mouse.up()
    page.wait_for_function("document.querySelector('#view-image').dataset.full === '1'", timeout=30_000)
    for mode in ("depth", "features"):
        page.select_option("#mode", mode)
        page.wait_for_function(f"document.querySelector('#view-image').dataset.mode === '{mode}'", timeout=30_000)

    # a text query on a server without an image-text model: the server's reason is shown
    r = httpx.post(f"{server.url}/v1/sessions/{sid}/query", json={"text": "chair"}, headers=server.headers)
    assert r.status_code == 409
    reason = r.json()["detail"]["message"]
    page.fill("#text-query", "chair")
    page.press("#text-query", "Enter")
    page.wait_for_function("document.querySelector('#ask-result').dataset.code === 'text_queries_unavailable'",
                           timeout=30_000)
    assert reason in page.inner_text("#ask-result")
    _no_key_in_urls(page, server)
    assert not page.errors, page.errors


def test_text_query_answers_with_a_model(page, server, scene):
    frames, K = scene
    with OmgsClient(server.url, api_key=KEY) as c:
        sid = c.create_session(name="viewer-clip", intrinsics=K, config=CHEAP).session_id
        _stream(server, sid, frames)
        c.finalize(sid, timeout=300)
    _open(page, server, sid)
    page.wait_for_function("document.querySelector('#view-image').dataset.full === '1'", timeout=30_000)
    answers = []
    page.on("response", lambda r: answers.append((r.url.rsplit("/", 1)[-1], r.status)))
    page.fill("#text-query", "chair")
    with page.expect_response(lambda r: r.url.endswith("/query")) as query:
        page.press("#text-query", "Enter")
    page.wait_for_selector("#ask-count", timeout=30_000)
    q = query.value.json()
    assert query.value.status == 200 and q["mask_width"] == W and q["mask_height"] == H and q["mask_png_base64"]
    assert int(page.get_attribute("#ask-count", "data-count")) == q["count"]
    assert ("query", 200) in answers and ("render", 200) in answers
    assert page.get_attribute("#view-overlay", "data-kind") == "relevancy"
    assert "mask:" in page.inner_text("#ask-result")
    # the relevancy overlay covers the map (relevancy x coverage > 0 somewhere)
    lit = page.evaluate("""(() => { const c = document.querySelector('#view-overlay');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return [c.width, c.height, n]; })()""")
    assert lit[:2] == [W, H] and lit[2] > 0
    # relevancy as the view's output mode
    page.select_option("#mode", "relevancy")
    page.wait_for_function("document.querySelector('#view-image').dataset.mode === 'relevancy'", timeout=30_000)
    page.screenshot(path=str(ARTIFACTS / "text-query.png"), full_page=True)
    # the download buttons save the server's files (fetched with the key in a header)
    with page.expect_download() as dl:
        page.click("#dl-tum")
    tum = httpx.get(f"{server.url}/v1/sessions/{sid}/trajectory", headers=server.headers).text
    assert dl.value.suggested_filename.endswith(".tum") and open(dl.value.path()).read() == tum
    with page.expect_download() as dl:
        page.click("#dl-ply")
    assert dl.value.suggested_filename.endswith(".ply") and open(dl.value.path(), "rb").read(4) == b"ply\n"
    _no_key_in_urls(page, server)
    assert not page.errors, page.errors


def test_the_plots_look_down_the_device_gravity(page, server):
    """A session whose frames carry device poses with gravity (ARKit's world: y up): the viewer's plots take the
    device's up, not the OpenCV world's -y, and the rotation they use turns that up onto the plots' -y."""
    from omgs_client.sources import DeviceSample

    from omgs_engine.datasets.synthetic import render_sequence

    seq = list(render_sequence(1, frames=12, width=W, height=H))
    k = seq[0].intrinsics
    with OmgsClient(server.url, api_key=KEY) as c:
        sid = c.create_session(name="viewer-gravity", config=NO_TEXT_MODEL,
                               intrinsics={"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
                                           "height": k.height}).session_id
    with FrameStreamer(f"{server.ws_url}/v1/sessions/{sid}/stream", api_key=KEY) as st:
        for f in seq:
            st.send(f.image, f.timestamp, device=DeviceSample(tuple(f.gt_T_wc.ravel()), gravity=(0.0, -9.81, 0.0)))
        st.end(timeout=300)
    info = httpx.get(f"{server.url}/v1/sessions/{sid}", headers=server.headers).json()
    assert info["device"]["gravity"]["up"] == pytest.approx([0.0, 1.0, 0.0]) and info["device"]["gravity"]["frames"] == 12
    _open(page, server, sid)
    for plot in ("#traj-top", "#traj-3d"):
        page.wait_for_function(f"document.querySelector('{plot}').dataset.up === '0.000,1.000,0.000'",
                               timeout=30_000)
    turned = page.evaluate("""async () => { const g = await import('/viewer/geometry.js');
        return [[0, 1, 0], [0.6, 0, 0.8], [0, 0, -1]].map((u) => g.apply3(g.alignUp(u), u)); }""")
    for v in turned:
        assert v == pytest.approx([0.0, -1.0, 0.0], abs=1e-9)
    assert not page.errors, page.errors


def test_docs_are_served_offline(page, server):
    """/docs and /redoc load their scripts and styles from this server only, and Swagger UI renders the API."""
    page.goto(server.url + "/docs")
    page.wait_for_selector(".opblock-tag", timeout=20_000)
    assert page.get_by_text("/v1/sessions/{session_id}/events").count() >= 1
    html = httpx.get(server.url + "/docs").text + httpx.get(server.url + "/redoc").text
    assert "cdn." not in html and "fonts.googleapis" not in html
    hosts = {u.split("/")[2] for u in page.urls if u.startswith("http")}
    assert hosts == {f"127.0.0.1:{server.port}"}, hosts


def test_viewer_files_are_package_data():
    """A non-editable install ships every viewer file: each matches a package-data pattern in pyproject.toml."""
    import fnmatch
    from pathlib import Path

    import omgs_server

    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    root = Path(__file__).resolve().parents[2]
    patterns = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["omgs_server"]
    pkg = Path(omgs_server.__file__).parent
    files = [p.relative_to(pkg).as_posix() for p in (pkg / "viewer").rglob("*") if p.is_file()]
    assert "viewer/index.html" in files and "viewer/app.js" in files
    assert all(any(fnmatch.fnmatch(f, pat) for pat in patterns) for f in files), files
