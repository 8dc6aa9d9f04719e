"""Draw the pictures of docs/tutorial.md from a real run of the tutorial's commands on a synthetic video.

    python docs/images/make_tutorial_images.py [--keep DIR]

It renders a short video of a camera flying through a textured room (the
scene of ``regvggt demo``), runs ``regvggt reconstruct`` on it with
``--checkpoint random --fps 6 --export colmap,glb,ply`` on the CPU, and
writes, next to this file:

* ``tutorial_frames.png``  input frames and their depth maps (``OUT/depth/*.png``);
* ``tutorial_points.png``  ``points.ply`` and the cameras of ``poses_tum.txt``, drawn by matplotlib;
* ``tutorial_viewer.png``  the viewer of ``regvggt view`` in headless Chromium, showing the room's
  *true* geometry (written with the same ``view/`` writer reconstruct uses), since random
  weights give no scene to look at (skipped without chromium and viser).

The weights are random, so the first two pictures show what the files look
like, not a reconstruction. Needs av, matplotlib, Pillow (and viser +
chromium for the last picture); takes about a minute.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _scene(frames: int = 36, size=(320, 240)):
    from regvggt.app.demo import SyntheticScene

    return SyntheticScene(size[0], size[1], frames * 4, seed=3)  # a quarter of the loop: a smooth move


def render_video(path: str, frames: int = 36, fps: int = 12) -> None:
    import av

    scene = _scene(frames)
    size = (scene.w, scene.h)
    with av.open(path, "w") as c:
        s = c.add_stream("mpeg4", rate=fps)
        s.width, s.height, s.pix_fmt, s.bit_rate = size[0], size[1], "yuv420p", 4_000_000
        for t in range(frames):
            img = (scene.frame(t).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def save_small_png(img, path: str, colors: int = 96) -> None:
    """An adaptive-palette PNG: the pictures stay a few tens of KB."""
    from PIL import Image

    im = img if isinstance(img, Image.Image) else Image.fromarray(img)
    im.convert("RGB").quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    print(f"wrote {path} ({os.path.getsize(path) // 1024} KB)")


def frames_figure(out: str, path: str) -> None:
    from PIL import Image

    names = sorted(os.listdir(os.path.join(out, "colmap", "images")))
    pick = names[:: max(1, len(names) // 4)][:4]
    tiles = []
    for n in pick:
        k = os.path.splitext(n)[0]
        rgb = Image.open(os.path.join(out, "colmap", "images", n)).convert("RGB")
        depth = Image.open(os.path.join(out, "depth", f"{k}.png")).convert("RGB")
        tiles.append((rgb, depth))
    w, h = tiles[0][0].size
    sheet = Image.new("RGB", (len(tiles) * (w + 4) - 4, 2 * h + 4), "white")
    for i, (rgb, depth) in enumerate(tiles):
        sheet.paste(rgb, (i * (w + 4), 0))
        sheet.paste(depth, (i * (w + 4), h + 4))
    save_small_png(sheet, path)


def points_figure(out: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from regvggt.app.metrics.trajectory import read_tum
    from regvggt.app.ply import read_ply

    ply = read_ply(os.path.join(out, "points.ply"))
    pts, col = ply["points"], ply["colors"]
    keep = np.random.default_rng(0).permutation(len(pts))[:6000]
    traj = read_tum(os.path.join(out, "poses_tum.txt"))
    centres = traj.poses[:, :3, 3]
    fig = plt.figure(figsize=(5.2, 3.6), dpi=100)
    ax = fig.add_subplot(projection="3d")
    # OpenCV axes (y down, z forward) shown with z into the picture and y up
    ax.scatter(pts[keep, 0], pts[keep, 2], -pts[keep, 1], c=col[keep] / 255.0, s=1.5, linewidths=0)
    ax.plot(centres[:, 0], centres[:, 2], -centres[:, 1], "-o", color="crimson", ms=3, lw=1.2, label="cameras")
    both = np.concatenate([pts[keep], centres])
    lo, hi = np.percentile(both, 2, axis=0), np.percentile(both, 98, axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[2], hi[2])
    ax.set_zlim(-hi[1], -lo[1])
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("-y")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"points.ply ({len(pts):,} points) and poses_tum.txt", fontsize=9)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    from PIL import Image

    save_small_png(Image.open(tmp), path)
    os.remove(tmp)


def true_view_data(out: str, frames: int = 36, every: int = 3) -> None:
    """``out/view/`` of the room's true geometry: the demo's ray casting, kept as depth and world points."""
    import torch

    from regvggt.app.export import ExportFrame
    from regvggt.app.export.viewdata import ViewDataWriter

    scene = _scene(frames)
    w, h = scene.w, scene.h
    k_mat = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1]], np.float32)
    writer = ViewDataWriter(out)
    for i, t in enumerate(range(0, frames, every)):
        r, c = scene.pose(t)
        d = scene.rays @ r.T
        safe = torch.where(d.abs() < 1e-9, torch.full_like(d, 1e-9), d)
        dist = ((torch.sign(safe) * scene.half - c) / safe).min(dim=-1).values  # = depth: rays have z = 1
        world = (c + dist[..., None] * d).numpy().astype(np.float32)
        ext = np.concatenate([r.T.numpy(), (-r.T @ c).numpy()[:, None]], 1).astype(np.float32)
        img = (scene.frame(t).permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
        conf = (1.0 / dist).numpy().astype(np.float32)
        writer.add(ExportFrame(i, f"room#{t}", float(t), img, ext, k_mat, world, conf,
                               np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.int64)))


def viewer_figure(out: str, path: str) -> None:
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        import viser  # noqa: F401
    except ImportError:
        chromium = None
    if chromium is None:
        print("no chromium or viser: tutorial_viewer.png not drawn")
        return
    sys.path.insert(0, os.path.join(HERE, "..", "..", "tests"))
    import time

    from test_viewer import Browser  # the DevTools client of the viewer's browser test

    from regvggt.app import viewer

    true_view_data(out)
    server, scene = viewer.serve(out, port=0)
    scene.conf.value = 0
    browser = Browser(chromium)
    try:
        browser.call("Page.navigate", url=viewer.url_of(server, "127.0.0.1"))
        browser.wait_for_text("confidence percentile")
        scene.size.value = 2.5
        # the "software WebGL" notice of a GPU-less browser is not part of the viewer
        browser.call("Runtime.evaluate", expression="document.querySelectorAll('[class*=\"Notification\"]')"
                                                    ".forEach(e => e.remove())")
        time.sleep(3)
        save_small_png(browser.screenshot(), path, colors=160)
    finally:
        browser.close()
        server.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", default=None, metavar="DIR", help="run in DIR and keep it (default: a temporary folder)")
    args = ap.parse_args()
    work = args.keep or tempfile.mkdtemp(prefix="regvggt-tutorial-")
    os.makedirs(work, exist_ok=True)
    video_path, out = os.path.join(work, "room.mp4"), os.path.join(work, "out")
    render_video(video_path)
    from regvggt.app.cli.main import main as regvggt

    code = regvggt(["reconstruct", video_path, "--checkpoint", "random", "--out", out, "--overwrite",
                    "--device", "cpu", "--fps", "6", "--image-size", "224", "--export", "colmap,glb,ply"])
    if code != 0:
        return code
    frames_figure(out, os.path.join(HERE, "tutorial_frames.png"))
    points_figure(out, os.path.join(HERE, "tutorial_points.png"))
    viewer_figure(os.path.join(work, "room_truth"), os.path.join(HERE, "tutorial_viewer.png"))
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
