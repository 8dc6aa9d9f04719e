"""The browser viewer (viser): points coloured by their image, camera frustums, a frame slider, a confidence threshold.

:class:`SceneViewer` draws frames (the records of
:mod:`regvggt.app.export.viewdata`) into a viser server, one scene node of
points and one frustum per frame, with these controls:

* **frame** -- show frames up to this one (or only this one, with *only this frame*);
* **confidence percentile** -- per frame, hide points below this percentile of
  the frame's confidence (``reconstruct --conf-percentile``'s rule);
* **point size**, **show cameras**, and, while streaming, **follow the newest frame**;
* **play** -- steps the frame slider through the frames at **frames per second** (again: pause).

Points and frustums are sized by the scene's typical depth; ``regvggt view``
starts with the whole scene in view.

:func:`serve` shows a finished run's ``OUT/view/`` (``regvggt view``);
:class:`LiveView` is a per-frame sink that shows a run as it streams
(``regvggt reconstruct --live-view PORT``). viser is an optional
dependency (``pip install viser``), imported only here.
"""

from __future__ import annotations

import contextlib
import io
import math
import socket
import threading
import time

import numpy as np

from .errors import InputError, MissingExtra, info
from .export.viewdata import load_view_data, view_record
from .metrics.trajectory import rotmat_to_quat
from .writers import w2c_to_c2w


def require_viser():
    """Import ``viser`` or raise :class:`MissingExtra` (``pip install viser``)."""
    try:
        import viser
    except ImportError:
        raise MissingExtra("viser", "the viewer", extra="view") from None
    return viser


def check_port(port: int, flag: str = "--port") -> None:
    """A TCP port number, or 0 for any free one."""
    if not 0 <= int(port) <= 65535:
        raise InputError(f"{flag}: a port is 1..65535 (or 0 for any free one), got {port}")


def check_live_view(port: int) -> None:
    """Raise :class:`InputError` before any slow work when ``--live-view PORT`` cannot work."""
    check_port(port, "--live-view")
    require_viser()


def check_listen(host: str, flag: str = "--host") -> None:
    """Raise :class:`InputError` when nothing can listen on ``host``.

    viser tries the next port on every bind error and, when none binds,
    waits forever in its thread: an address that is not this machine's
    must be refused here.
    """
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0]
    except (socket.gaierror, UnicodeError) as e:
        raise InputError(f"{flag} {host}: cannot resolve it ({getattr(e, 'strerror', None) or e})") from None
    try:
        with socket.socket(family, kind, proto) as sock:
            sock.bind(addr)
    except OSError as e:
        raise InputError(f"{flag} {host}: cannot listen there ({e.strerror or e}); use 127.0.0.1, or 0.0.0.0 "
                         "for every interface") from None


def start_server(host: str = "127.0.0.1", port: int = 8080, host_flag: str = "--host", port_flag: str = "--port"):
    """A viser server on ``host:port`` (the next free port when taken); its own banner is not printed."""
    viser = require_viser()
    check_port(port, port_flag)
    check_listen(host, host_flag)
    with contextlib.redirect_stdout(io.StringIO()):
        try:
            server = viser.ViserServer(host=host, port=port, verbose=False)
        except OSError as e:
            raise InputError(f"cannot start the viewer on {host}:{port}: {e}") from None
    return server


def url_of(server, host: str) -> str:
    return f"http://{'localhost' if host in ('0.0.0.0', '::') else host}:{server.get_port()}"


def _wxyz(rotation: np.ndarray) -> np.ndarray:
    x, y, z, w = rotmat_to_quat(rotation)
    return np.array([w, x, y, z])


class SceneViewer:
    """Frames drawn into a viser ``server`` with the GUI described in the module docstring.

    Args:
        server: a ``viser.ViserServer``.
        follow: start with *follow the newest frame* on (live runs).
        max_points_per_frame: draw at most this many points of each frame (a fixed random subset).
    """

    def __init__(self, server, follow: bool = False, max_points_per_frame: int | None = None):
        self.server, self.max_points_per_frame = server, max_points_per_frame
        self.frames: list[dict] = []
        self.points, self.cameras = [], []  # scene handles per frame
        self.scale: float | None = None  # the scene's typical depth: frustum and point sizes (first frame, or all)
        self._lock = threading.RLock()
        self._player: threading.Thread | None = None
        self._playing = threading.Event()
        server.scene.set_up_direction("-y")  # OpenCV world: the first camera's y axis points down
        gui = server.gui
        self.status = gui.add_markdown("waiting for frames")
        self.frame = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0,
                                    hint="show the frames up to this one")
        self.play = gui.add_button("play", hint="step the frame slider through the frames, from the first")
        self.fps = gui.add_slider("frames per second", min=1, max=30, step=1, initial_value=5)
        self.only = gui.add_checkbox("only this frame", False)
        self.conf = gui.add_slider("confidence percentile", min=0, max=99, step=1, initial_value=50,
                                   hint="per frame, hide points below this percentile of its confidence")
        self.size = gui.add_slider("point size", min=0.1, max=5.0, step=0.1, initial_value=1.0,
                                   hint="relative to the scene's scale")
        self.show_cameras = gui.add_checkbox("show cameras", True)
        self.follow = gui.add_checkbox("follow the newest frame", follow)
        self.frame.on_update(lambda _: self._update_visibility())
        self.only.on_update(lambda _: self._update_visibility())
        self.show_cameras.on_update(lambda _: self._update_visibility())
        self.conf.on_update(lambda _: self._redraw_points())
        self.size.on_update(lambda _: self._redraw_points())
        self.play.on_click(lambda _: self.toggle_play())

    # ------------------------------------------------------------------ frames

    def add_frame(self, d: dict) -> None:
        """Draw one frame record (``xyz``, ``rgb``, ``conf``, ``extrinsic``, ``intrinsic``, ``size``, ``thumbnail``)."""
        with self._lock:
            if self.max_points_per_frame is not None and len(d["xyz"]) > self.max_points_per_frame:
                keep = np.sort(np.random.default_rng(len(self.frames)).choice(
                    len(d["xyz"]), self.max_points_per_frame, replace=False))
                d = d | {k: d[k][keep] for k in ("xyz", "rgb", "conf")}
            k = len(self.frames)
            self.frames.append(d)
            if k == 0:
                self.scale = self.scale or self._scene_scale(d)
                self._set_initial_camera(d)
            self.points.append(self._draw_points(k))
            self.cameras.append(self._draw_camera(k))
            self.frame.max = max(1, k)
            if self.follow.value or k == 0:
                self.frame.value = k
            self._update_visibility()
            n_pts = sum(len(f["xyz"]) for f in self.frames)
            self.status.content = f"**{len(self.frames)}** frames, {n_pts:,} points"

    def _scene_scale(self, d: dict) -> float:
        """The first frame's median depth (its points' typical distance from the camera when most are behind it)."""
        xyz = np.asarray(d["xyz"], np.float64)
        if len(xyz) == 0:
            return 1.0
        ext = np.asarray(d["extrinsic"], np.float64)
        z = xyz @ ext[:3, :3][2] + ext[2, 3]
        if (z > 0).mean() >= 0.5:
            return float(np.median(z[z > 0]))
        dist = float(np.median(np.linalg.norm(xyz - w2c_to_c2w(ext)[:3, 3], axis=1)))
        return dist if dist > 0 else 1.0

    def _set_initial_camera(self, d: dict) -> None:
        """Behind and above the first camera, looking at the middle of its points."""
        c2w = w2c_to_c2w(d["extrinsic"])
        centre, fwd, down = c2w[:3, 3], c2w[:3, 2], c2w[:3, 1]
        target = np.median(d["xyz"], axis=0) if len(d["xyz"]) else centre + fwd * self.scale
        cam = self.server.initial_camera
        cam.position = tuple(centre - fwd * self.scale * 0.5 - down * self.scale * 0.3)
        cam.look_at = tuple(float(v) for v in target)
        cam.up = tuple(-down)

    def frame_scene(self, frames: list[dict]) -> None:
        """Aim the initial camera so that the points of all ``frames`` (their 2-98 percentile box, the
        outliers of a point map left out) fill the view, from behind and above the first camera."""
        xyz = np.concatenate([np.asarray(f["xyz"], np.float64)[::max(1, len(f["xyz"]) // 500)] for f in frames])
        xyz = xyz[np.isfinite(xyz).all(1)]
        if len(xyz) == 0:
            return
        lo, hi = np.percentile(xyz, [2, 98], axis=0)
        centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-6)
        c2w = w2c_to_c2w(frames[0]["extrinsic"])
        fwd, down = c2w[:3, 2], c2w[:3, 1]
        cam = self.server.initial_camera
        half_fov = float(getattr(cam, "fov", math.radians(50))) / 2
        view = fwd + 0.4 * down  # looking forward and a little down
        view /= np.linalg.norm(view)
        cam.position = tuple(float(v) for v in centre - view * 1.1 * radius / math.sin(half_fov))  # the box's sphere
        cam.look_at = tuple(float(v) for v in centre)
        cam.up = tuple(float(v) for v in -down)

    def toggle_play(self) -> None:
        """Start stepping the frame slider at ``frames per second`` (from the first frame), or stop it."""
        if self._playing.is_set():
            self._playing.clear()
            return
        self._playing.set()
        self.play.label = "pause"
        self._player = threading.Thread(target=self._run_player, name="regvggt-play", daemon=True)
        self._player.start()

    def _run_player(self) -> None:
        try:
            t = 0
            while self._playing.is_set() and t < len(self.frames):
                self.frame.value = t
                t += 1
                time.sleep(1.0 / max(1.0, float(self.fps.value)))
        finally:
            self._playing.clear()
            self.play.label = "play"

    def _mask(self, k: int) -> np.ndarray:
        c = self.frames[k]["conf"]
        p = float(self.conf.value)
        if p <= 0 or len(c) == 0:
            return np.ones(len(c), bool)
        return c >= np.percentile(c, p)

    def _draw_points(self, k: int):
        d, m = self.frames[k], self._mask(k)
        xyz, rgb = d["xyz"][m], d["rgb"][m]
        if len(xyz) == 0:  # viser needs at least one point: an invisible placeholder
            xyz, rgb = np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8)
        return self.server.scene.add_point_cloud(
            f"/frames/{k:06d}/points", np.ascontiguousarray(xyz, np.float32), np.ascontiguousarray(rgb, np.uint8),
            point_size=float(self.size.value) * 0.004 * self.scale, point_shape="rounded", precision="float32",
            visible=len(d["xyz"][m]) > 0)

    def _draw_camera(self, k: int):
        d = self.frames[k]
        w, h = d["size"]
        fy = float(d["intrinsic"][1][1])
        c2w = w2c_to_c2w(d["extrinsic"])
        return self.server.scene.add_camera_frustum(
            f"/frames/{k:06d}/camera", fov=2 * math.atan2(h / 2, fy), aspect=w / h, scale=0.1 * self.scale,
            thickness=1.5, thickness_units="screen", color=(230, 60, 40), image=d.get("thumbnail"),
            wxyz=_wxyz(c2w[:3, :3]), position=c2w[:3, 3])

    # ------------------------------------------------------------------ controls

    def visible_frames(self) -> list[int]:
        """The frames the controls show now."""
        t = min(int(self.frame.value), len(self.frames) - 1)
        return [t] if self.only.value else list(range(t + 1))

    def _update_visibility(self) -> None:
        with self._lock:
            if not self.frames:
                return
            shown = set(self.visible_frames())
            for k, (p, c) in enumerate(zip(self.points, self.cameras)):
                p.visible = k in shown and bool(self._mask(k).any())
                c.visible = k in shown and bool(self.show_cameras.value)

    def _redraw_points(self) -> None:
        with self._lock:
            for k in range(len(self.frames)):
                self.points[k] = self._draw_points(k)  # the same name replaces the node
            self._update_visibility()


def serve(out: str, host: str = "127.0.0.1", port: int = 8080, max_points: int = 2_000_000):
    """Show the reconstruction in ``out`` (its ``view/`` frames); returns ``(server, scene)``, serving in threads.

    Raises :class:`InputError` when ``out`` has no view data or viser is missing.
    """
    require_viser()
    check_port(port)
    check_listen(host)  # before the frames load
    frames = load_view_data(out)
    if max_points < 1:
        raise InputError(f"--max-points must be >= 1, got {max_points}")
    server = start_server(host, port)
    scene = SceneViewer(server, max_points_per_frame=max(1, max_points // len(frames)))
    # all frames are known: sizes from the typical depth over them, the view around all of their points
    step = max(1, len(frames) // 50)
    scene.scale = float(np.median([scene._scene_scale(d) for d in frames[::step]]))
    for d in frames:
        scene.add_frame(d)
    scene.frame_scene(frames)
    scene.frame.value = len(frames) - 1
    return server, scene


def wait_for_interrupt(poll: float = 0.5) -> None:
    """Block until Ctrl-C (returns normally then)."""
    try:
        while True:
            time.sleep(poll)
    except KeyboardInterrupt:
        pass


class LiveView:
    """A per-frame sink (``add`` / ``close``) that draws each finished frame into a browser viewer as it arrives.

    The server starts at construction; :meth:`wait` blocks until Ctrl-C,
    :meth:`stop` shuts it down.
    """

    def __init__(self, port: int = 8080, host: str = "127.0.0.1"):
        self.host = host
        self.server = start_server(host, port, "--view-host", "--live-view")
        self.scene = SceneViewer(self.server, follow=True)
        self.url = url_of(self.server, host)
        info(f"live view at {self.url}")

    def add(self, frame) -> None:
        self.scene.add_frame(view_record(frame))

    def close(self) -> None:
        with self.scene._lock:
            if self.scene.frames:
                self.scene.status.content += " (finished)"

    def wait(self) -> None:
        info(f"the live view stays at {self.url}; press Ctrl-C to quit")
        wait_for_interrupt()

    def stop(self) -> None:
        self.server.stop()
