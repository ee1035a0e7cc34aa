"""kinesoft.view.LiveView in a real browser: Debian's headless Chromium opens the page; the scene holds three finger
meshes (server handles, the client's scene tree, and the client's own render), and a screenshot is non-blank.

Skips when viser or chromium is missing (CI's bootstrap installs chromium: apt-get install -y chromium).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("viser")
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="headless chromium not installed (apt-get install chromium)")

from kinesoft.view.live import LiveView, ViewStatus, free_port  # noqa: E402


def _cdp(ws_url: str, method: str, params: dict | None = None) -> dict:
    """One Chrome DevTools Protocol call."""
    from websockets.sync.client import connect

    with connect(ws_url, max_size=2**27, open_timeout=20) as ws:
        ws.send(json.dumps({"id": 1, "method": method, "params": params or {}}))
        while True:
            m = json.loads(ws.recv(timeout=60))
            if m.get("id") == 1:
                if "error" in m:
                    raise RuntimeError(f"CDP {method}: {m['error']}")
                return m["result"]


def _wait(cond, timeout: float, what: str):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def moe_view():
    from kinesoft.data.demos import mount_matrix
    from kinesoft.hand import HandDesign
    from kinesoft.shape import load_pretrained

    est = load_pretrained("moe")
    hand = HandDesign.moe()
    rest = est.rest_vertices.numpy().astype(np.float64)
    view = LiveView(est.surface_faces.numpy(), np.stack([mount_matrix(m) for m in hand.mounts]),
                    rest_vertices=rest, sensor_paths_rest=hand.fingers[0].sensors, port=0)
    # three fingers, each bent a little differently (a stand-in for estimator output) and a strain pattern
    y = rest[:, 1:2]
    verts = np.stack([rest + np.array([[0.02 * k - 0.02, 0.0, 0.01]]) * (y / 0.1) ** 2 for k in range(3)])
    strain = np.array([[0.02, -0.02, 0.01, -0.01]] * 3)
    cloud = np.random.default_rng(0).normal([0.0, 0.0, 0.08], 0.02, size=(300, 3))
    view.update(verts, strain=strain, points=cloud, status=ViewStatus(time_s=1.0, sensor_bad=np.zeros((3, 4), bool)))
    yield view
    view.close()


def test_browser_sees_three_finger_meshes(moe_view, tmp_path):
    view = moe_view
    assert all(h is not None for h in view.fingers) and len(view.fingers) == 3
    dbg = free_port()
    profile = tmp_path / "profile"
    proc = subprocess.Popen(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={profile}", f"--remote-debugging-port={dbg}", "--window-size=1000,700", view.url],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait(lambda: view.n_clients >= 1, 60, "the browser to connect")
        pages = _wait(lambda: [p for p in json.load(urllib.request.urlopen(f"http://127.0.0.1:{dbg}/json/list"))
                               if p.get("url", "").startswith(view.url)], 30, "the page in chromium")
        ws = pages[0]["webSocketDebuggerUrl"]

        def tree() -> str:
            r = _cdp(ws, "Runtime.evaluate", {"expression": "document.body.innerText", "returnByValue": True})
            return r["result"].get("value", "")

        text = _wait(lambda: (lambda t: t if all(f"finger{k}" in t for k in range(3)) else "")(tree()), 60,
                     "the client's scene tree to list the fingers")
        assert sum(f"/finger{k}" in text or f"finger{k}" in text for k in range(3)) == 3
        assert "target0" not in text  # no targets given: none were sent

        # the client itself renders the scene: with the fingers hidden the picture changes
        client = next(iter(view.server.get_clients().values()))
        with_fingers = client.get_render(height=240, width=320).astype(float)
        for h in view.fingers:
            h.visible = False
        time.sleep(0.5)
        without = client.get_render(height=240, width=320).astype(float)
        for h in view.fingers:
            h.visible = True
        changed = np.abs(with_fingers - without).max(axis=-1) > 30
        assert changed.mean() > 0.002, f"hiding the finger meshes changed only {changed.mean():.4%} of the pixels"

        time.sleep(0.5)
        shot = base64.b64decode(_cdp(ws, "Page.captureScreenshot", {"format": "png"})["data"])
        out = Path(tmp_path / "view.png")
        out.write_bytes(shot)
        import matplotlib.image

        img = matplotlib.image.imread(str(out))
        assert img.shape[0] >= 400 and img.shape[1] >= 900  # the window minus the headless chrome
        assert float(img[..., :3].std()) > 0.02, "screenshot is blank"
        if os.environ.get("KINESOFT_VIEW_SCREENSHOT"):  # a path: keep the screenshot for a person to look at
            shutil.copy(out, os.environ["KINESOFT_VIEW_SCREENSHOT"])
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_recording_buttons_queue_events(moe_view):
    got = []
    moe_view._on_event = got.append
    for name in ("start", "discard", "stop"):
        moe_view._emit(name)  # what a click on the button calls (viser's on_click)
    assert moe_view.events() == ["start", "discard", "stop"] and got == ["start", "discard", "stop"]
    assert moe_view.events() == []
    assert set(moe_view.buttons) == {"start", "stop", "discard"}


def test_update_rejects_wrong_shapes(moe_view):
    with pytest.raises(ValueError, match="vertices must be \\[F, N, 3\\] with F = 3"):
        moe_view.update(np.zeros((2, 1601, 3)))


def test_missing_viser_gives_install_hint(monkeypatch):
    import sys

    import kinesoft.view.live as live

    monkeypatch.setitem(sys.modules, "viser", None)
    with pytest.raises(ImportError, match=r"pip install 'kinesoft\[view\]'"):
        live.require_viser()
