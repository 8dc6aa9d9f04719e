"""``regvggt view`` and ``reconstruct --live-view``: the view data, the viser scene and its controls, and the page
drawn by a real headless Chromium (through the DevTools protocol).

The browser tests skip when viser or Chromium is missing, except under
``CI=true`` on a machine where ``.ci/run`` can install Chromium (root and
apt-get): there a missing browser is a failure, not a skip.
"""

import base64
import builtins
import io
import json
import os
import shutil
import subprocess
import tempfile
import time
import urllib.request

import numpy as np
import pytest

from regvggt.app.cli.main import main
from regvggt.app.errors import InputError
from regvggt.app.export import ExportFrame
from regvggt.app.export.viewdata import THUMBNAIL_WIDTH, ViewDataWriter, load_view_data, view_record

Image = pytest.importorskip("PIL.Image")

W, H = 56, 42
MAGENTA = (255, 0, 255)


def plane_frames(n=4, color=MAGENTA):
    """A camera sliding along x in front of a wavy wall 2 units away; every pixel has colour ``color``."""
    frames = []
    k_mat = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]], np.float32)
    for k in range(n):
        ext = np.eye(4, dtype=np.float32)[:3]
        ext[0, 3] = -0.2 * k
        v, u = np.mgrid[0:H, 0:W]
        z = 2.0 + 0.1 * np.sin(u / 5.0)
        cam = np.stack([(u - W / 2) / 50 * z, (v - H / 2) / 50 * z, z], -1)
        world = (cam - ext[:, 3]).astype(np.float32)
        img = np.zeros((H, W, 3), np.uint8)
        img[:] = color
        conf = (1 + np.random.default_rng(k).random((H, W))).astype(np.float32)
        frames.append(ExportFrame(k, f"f{k}.png", float(k), img, ext, k_mat, world, conf,
                                  world.reshape(-1, 3)[:5], img.reshape(-1, 3)[:5], np.arange(5)))
    return frames


def write_view(out, frames):
    w = ViewDataWriter(str(out))
    for f in frames:
        w.add(f)
    w.close()
    return str(out)


# --------------------------------------------------------------------------- #
# The view data (no viser needed)
# --------------------------------------------------------------------------- #

def test_view_data_round_trip(tmp_path):
    frames = plane_frames(n=2)
    frames[1].world_points[0, :3] = np.nan  # not finite: left out
    write_view(tmp_path, frames)
    got = load_view_data(str(tmp_path))
    assert [d["index"] for d in got] == [0, 1] and got[1]["name"] == "f1.png" and got[1]["timestamp"] == 1.0
    for d, f in zip(got, frames):
        n_finite = int(np.isfinite(f.world_points).all(-1).sum())
        assert len(d["xyz"]) == min(n_finite, 4096) == len(d["conf"]) == len(d["rgb"])
        assert np.isfinite(d["xyz"]).all()
        # every confidence is kept, not only the points above --conf-percentile
        assert d["conf"].min() < np.percentile(f.conf, 5)
        # the stored points are world points of the frame, with their own confidence
        flat, conf = f.world_points.reshape(-1, 3), f.conf.reshape(-1)
        j = np.flatnonzero((flat == d["xyz"][0]).all(1))[0]
        assert conf[j] == d["conf"][0]
        np.testing.assert_array_equal(d["extrinsic"], f.extrinsic)
        assert d["size"] == (W, H) and d["thumbnail"].shape == (H, W, 3)
    big = plane_frames(n=1)[0]
    big.image = np.zeros((400, 640, 3), np.uint8)
    big.world_points = np.zeros((400, 640, 3), np.float32)
    big.conf = np.ones((400, 640), np.float32)
    r = view_record(big)
    assert len(r["xyz"]) == 4096 and r["thumbnail"].shape == (100, THUMBNAIL_WIDTH, 3)


def test_view_data_missing(tmp_path, capsys):
    with pytest.raises(InputError, match="has no view/NNNNNN.npz"):
        load_view_data(str(tmp_path))
    code = main(["view", str(tmp_path / "nope")])
    err = capsys.readouterr().err
    assert code == 2 and "regvggt: error:" in err and "Traceback" not in err


def test_viewer_without_viser(tmp_path, capsys, monkeypatch):
    real_import = builtins.__import__

    def no_viser(name, *a, **kw):
        if name == "viser" or name.startswith("viser."):
            raise ImportError("No module named 'viser'")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_viser)
    out = write_view(tmp_path / "out", plane_frames(n=1))
    code = main(["view", out])
    err = capsys.readouterr().err
    assert code == 2 and "the viewer needs the 'viser' package" in err and "pip install viser" in err
    assert "pip install regvggt[" not in err  # not on an index: the package itself is named
    code = main(["reconstruct", out, "--checkpoint", "x.pth", "--out", str(tmp_path / "o"), "--live-view", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "'viser'" in err and not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- #
# The viser scene and its controls
# --------------------------------------------------------------------------- #

@pytest.fixture()
def viewer():
    pytest.importorskip("viser")
    from regvggt.app import viewer

    return viewer


def test_scene_controls(tmp_path, viewer):
    out = write_view(tmp_path, plane_frames(n=4))
    server, scene = viewer.serve(out, port=0)
    try:
        assert len(scene.frames) == 4 and scene.frame.value == 3 and scene.frame.max == 3
        assert all(p.visible for p in scene.points) and all(c.visible for c in scene.cameras)
        scene.frame.value = 1
        assert [p.visible for p in scene.points] == [True, True, False, False]
        scene.only.value = True
        assert [p.visible for p in scene.points] == [False, True, False, False] and scene.visible_frames() == [1]
        scene.show_cameras.value = False
        assert not any(c.visible for c in scene.cameras)
        n50 = [int(scene._mask(k).sum()) for k in range(4)]
        scene.conf.value = 90
        n90 = [int(scene._mask(k).sum()) for k in range(4)]
        conf = [f["conf"] for f in scene.frames]
        assert n90 == [int((c >= np.percentile(c, 90)).sum()) for c in conf] and all(a > b for a, b in zip(n50, n90))
        # a point budget keeps a random subset of each frame
        server2, scene2 = viewer.serve(out, port=0, max_points=400)
        assert [len(f["xyz"]) for f in scene2.frames] == [100] * 4
        server2.stop()
        with urllib.request.urlopen(viewer.url_of(server, "127.0.0.1"), timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read().lower()
    finally:
        server.stop()


def test_view_frames_the_scene_plays_and_scales(tmp_path, viewer):
    frames = plane_frames(n=6)
    out = write_view(tmp_path / "a", frames)
    server, scene = viewer.serve(out, port=0)
    try:
        # the points in front of the initial camera and inside its (vertical) field of view, but for outliers
        cam = server.initial_camera
        pos, look, up = (np.array(v, np.float64) for v in (cam.position, cam.look_at, cam.up))
        fwd = (look - pos) / np.linalg.norm(look - pos)
        xyz = np.concatenate([f["xyz"] for f in scene.frames]).astype(np.float64)
        rel = xyz - pos
        depth = rel @ fwd
        off_axis = np.linalg.norm(rel - depth[:, None] * fwd, axis=1)
        inside = np.arctan2(off_axis, depth) < float(cam.fov) / 2
        assert (depth > 0).all() and inside.mean() > 0.98 and np.arctan2(off_axis, depth).max() > float(cam.fov) / 4
        # play: the slider steps through every frame from the first, then stops
        scene.fps.value = 30
        seen = []
        scene.frame.on_update(lambda _: seen.append(int(scene.frame.value)))
        scene.toggle_play()
        assert scene.play.label == "pause"
        scene._player.join(timeout=10)
        assert seen == list(range(6)) and scene.play.label == "play" and not scene._playing.is_set()
        scene.fps.value = 1
        scene.toggle_play()
        scene.toggle_play()  # pause
        scene._player.join(timeout=5)
        assert not scene._player.is_alive() and int(scene.frame.value) < 5
    finally:
        server.stop()
    # the same scene 10x larger: points and frustums 10x larger
    big = [ExportFrame(f.index, f.name, f.timestamp, f.image, f.extrinsic * [1, 1, 1, 10], f.intrinsic,
                       f.world_points * 10, f.conf, f.xyz * 10, f.rgb, f.pixels) for f in frames]
    server2, scene2 = viewer.serve(write_view(tmp_path / "b", big), port=0)
    server3, scene3 = viewer.serve(out, port=0)
    try:
        assert scene2.scale == pytest.approx(10 * scene3.scale, rel=1e-5)
    finally:
        server2.stop()
        server3.stop()


# --------------------------------------------------------------------------- #
# A real browser
# --------------------------------------------------------------------------- #

def _chromium() -> str:
    for name in (os.environ.get("REGVGGT_CHROMIUM", ""), "chromium", "chromium-browser", "google-chrome",
                 "google-chrome-stable"):
        if name and shutil.which(name):
            return shutil.which(name)
    can_install = shutil.which("apt-get") and hasattr(os, "geteuid") and os.geteuid() == 0
    if os.environ.get("CI") == "true" and can_install:
        pytest.fail("CI: no chromium, though .ci/run installs it where apt-get and root are available")
    pytest.skip("no chromium (apt-get install chromium) for the browser test")


class Browser:
    """Headless Chromium driven through the DevTools protocol (websockets, which viser depends on)."""

    def __init__(self, binary: str, timeout: float = 30.0):
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="regvggt-chromium-")
        self.proc = subprocess.Popen(
            [binary, "--headless=new", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--window-size=900,650", "--remote-debugging-port=0",
             "--remote-debugging-address=127.0.0.1", f"--user-data-dir={self.profile}", "--no-first-run",
             "--disable-extensions", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port_file = os.path.join(self.profile, "DevToolsActivePort")
            deadline = time.monotonic() + timeout
            while not (os.path.exists(port_file) and open(port_file).read().strip()):
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    raise RuntimeError("chromium did not open its DevTools port")
                time.sleep(0.1)
            port = int(open(port_file).read().split()[0])
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
                page = next(t for t in json.load(r) if t["type"] == "page")
            self.ws = connect(page["webSocketDebuggerUrl"], open_timeout=10, max_size=None)
            self.n = 0
        except BaseException:
            self.close()
            raise

    def call(self, method: str, timeout: float = 30.0, **params) -> dict:
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg["result"]

    def text(self) -> str:
        r = self.call("Runtime.evaluate", expression="document.body ? document.body.innerText : ''",
                      returnByValue=True)
        return r["result"].get("value", "")

    def wait_for_text(self, needle: str, timeout: float = 45.0) -> str:
        deadline, text = time.monotonic() + timeout, ""
        while needle not in text:
            if time.monotonic() > deadline:
                raise AssertionError(f"{needle!r} not on the page after {timeout} s; page text: {text[:500]!r}")
            time.sleep(0.3)
            text = self.text()
        return text

    def screenshot(self) -> np.ndarray:
        png = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def close(self) -> None:
        ws = getattr(self, "ws", None)
        if ws is not None:
            ws.close()
        self.proc.kill()
        self.proc.wait(10)
        shutil.rmtree(self.profile, ignore_errors=True)


def _magenta(shot: np.ndarray) -> int:
    """Pixels of the points' colour (shaded magenta: red and blue high, green low)."""
    r, g, b = (shot[..., i].astype(int) for i in range(3))
    return int(((r > 150) & (b > 150) & (g < 120) & (np.abs(r - b) < 60)).sum())


def _settled(browser: Browser, seconds: float = 2.5) -> np.ndarray:
    time.sleep(seconds)  # software WebGL draws a few frames after a change
    return browser.screenshot()


def test_browser_draws_the_scene_and_follows_the_controls(tmp_path, viewer):
    binary = _chromium()
    out = write_view(tmp_path, plane_frames(n=4))
    server, scene = viewer.serve(out, port=0)
    clients = []
    server.on_client_connect(lambda c: clients.append(c.client_id))
    browser = Browser(binary)
    try:
        scene.show_cameras.value = False  # the frustums' thumbnails are magenta too: count points only
        browser.call("Page.navigate", url=viewer.url_of(server, "127.0.0.1"))
        text = browser.wait_for_text("confidence percentile")
        assert "4 frames" in text and "frame" in text and "show cameras" in text
        # viser counts a client from its first camera message and runs sync connect callbacks on a thread
        # pool: the page can show the GUI before the callback has run
        deadline = time.monotonic() + 10.0
        while not clients and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(clients) == 1
        all_points = _magenta(_settled(browser))
        assert all_points > 2000, all_points
        scene.conf.value = 95  # 5% of each frame's points
        few = _magenta(_settled(browser))
        assert few < 0.6 * all_points, (few, all_points)
        scene.conf.value = 0
        scene.show_cameras.value = True
        scene.points[0].visible = scene.points[1].visible = scene.points[2].visible = scene.points[3].visible = False
        cameras_only = _magenta(_settled(browser))  # the thumbnails inside the frustums
        assert cameras_only > 500, cameras_only
    finally:
        browser.close()
        server.stop()


# --------------------------------------------------------------------------- #
# reconstruct --live-view
# --------------------------------------------------------------------------- #



def test_live_view_grows_while_streaming(tmp_path, capsys, ckpt, viewer, monkeypatch):
    inp = tmp_path / "imgs"
    inp.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        Image.fromarray(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8)).save(inp / f"f{i}.png")
    seen, pages = [], []
    real_add = viewer.LiveView.add

    def add(self, frame):
        real_add(self, frame)
        seen.append((frame.index, len(self.scene.frames), os.path.exists(tmp_path / "out" / "run.json")))

    def wait(self):  # instead of serving until Ctrl-C: fetch the page once
        with urllib.request.urlopen(self.url, timeout=10) as r:
            pages.append((r.status, len(self.scene.frames), self.scene.status.content))

    monkeypatch.setattr(viewer.LiveView, "add", add)
    monkeypatch.setattr(viewer.LiveView, "wait", wait)
    code = main(["reconstruct", str(inp), "--checkpoint", ckpt[0], "--config", ckpt[1], "--out",
                 str(tmp_path / "out"), "--device", "cpu", "--live-view", "0"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "live view at http://127.0.0.1:" in err
    assert [s[:2] for s in seen] == [(0, 1), (1, 2), (2, 3)]  # one frame at a time, as each finished
    assert pages == [(200, 3, pages[0][2])] and pages[0][2].endswith("(finished)")
    assert len(load_view_data(str(tmp_path / "out"))) == 3
