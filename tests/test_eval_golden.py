"""Our metrics against the reference tools on small synthetic inputs; only the numbers are kept here, computed once
with the tools (versions below) in a throwaway environment. A drift beyond the paper's last printed digit
(3 decimals) fails.

* ATE / RPE: evo, with the protocol's flags (CUT3R / TTT3R's ``eval_metrics``: ``ape``/``rpe`` with
  ``align=True, correct_scale=True``, RPE ``delta=1`` frame, all pairs).
* Video depth: TTT3R's ``eval/video_depth`` (``tools.depth_evaluation``, identical in CUT3R) as its
  ``eval_depth.py`` runs Bonn: each predicted frame resized to the GT by ``cv2.resize(..., INTER_CUBIC)``,
  ``max_depth=70``, ``align_with_scale`` ("scale"), ``align_with_lad2`` ("scale&shift"), ``metric_scale``, on the
  CPU; the fitted scale and shift read back from the returned aligned map by least squares.
* 3D reconstruction: TTT3R's ``eval/mv_recon``: ``Regr3D_t_ScaleShiftInv(L21, norm_mode=False, gt_scale=True)
  .get_all_pts3d_t`` on views built from :func:`golden_reconstruction` (the prediction as
  ``pts3d_in_other_view``), then ``launch.py``'s steps: the 224 centre crop, the GT median depth added back and
  both clouds moved to the GT world by the first camera's pose, valid pixels only, Open3D's
  ``voxel_down_sample`` (when ``--voxel_size`` > 0), ``registration_icp`` (point-to-point, 0.1, identity start),
  ``estimate_normals()`` and ``utils.accuracy`` / ``utils.completion`` (NC: the mean of their two).
"""

import numpy as np
import pytest

from regvggt.app.metrics import depth as D
from regvggt.app.metrics import points as P
from regvggt.app.metrics.trajectory import Trajectory, trajectory_metrics

EVO_VERSION = "v1.38.1"  # numpy 2.4.6
EVO = {"ate": 0.03595833153439438, "rpe_trans": 0.05215923492405695, "rpe_rot": 1.027050134838293}
PRINTED = 0.5e-3  # half a unit of the third decimal


def _rot(axis, angle):
    """Rodrigues: rotation by ``angle`` about ``axis`` (need not be unit)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def golden_trajectories(n=16):
    """GT: a turning arc; estimate: the GT in another frame and scale (Sim(3)), with smooth pose errors."""
    gt, est = [], []
    s, r0, t0 = 2.5, _rot([0.3, 1.0, -0.2], 0.7), np.array([1.0, -2.0, 0.5])
    for i in range(n):
        g = np.eye(4)
        g[:3, :3] = _rot([0.1, 1.0, 0.05], 0.08 * i)
        g[:3, 3] = [0.3 * np.sin(0.2 * i), 0.02 * i, 0.25 * i]
        e = np.eye(4)
        e[:3, :3] = r0 @ g[:3, :3] @ _rot([np.cos(i), 1.0, np.sin(i)], 0.02 * np.sin(1.3 * i))
        e[:3, 3] = s * (r0 @ (g[:3, 3] + 0.03 * np.array([np.sin(2.1 * i), np.cos(1.7 * i), np.sin(0.9 * i)]))) + t0
        gt.append(g)
        est.append(e)
    return np.stack(gt), np.stack(est)


def test_ate_rpe_match_evo():
    gt, est = golden_trajectories()
    t = np.arange(len(gt), dtype=np.float64)
    r = trajectory_metrics(Trajectory(t, est), Trajectory(t, gt), align="sim3", match="order", all_pairs=True)
    for key, want in EVO.items():
        assert abs(r[key] - want) < PRINTED, (key, r[key], want)
    # and far tighter than that: the same computation
    np.testing.assert_allclose([r[k] for k in EVO], list(EVO.values()), rtol=1e-8)


# --------------------------------------------------------------------------- #
# Video depth and 3D reconstruction against the reference evaluation code
# --------------------------------------------------------------------------- #

def _scene(y, x, t):
    """A smooth depth field (metres) over ``y, x`` in [0, 1] at frame ``t``."""
    return 3.0 + 6.0 * x + 2.0 * np.sin(3.0 * y + 0.7 * t) + 3.0 * x * y


def golden_video_depth(frames=3, h=48, w=64, ph=27, pw=37):
    """GT ``(T, h, w)`` float64 as Bonn's loader reads it (holes -1, a window beyond 70 m) and a prediction
    ``(T, ph, pw)`` float32 at another resolution: a non-affine function of the depth, with relative errors."""
    gts, preds = [], []
    for t in range(frames):
        y, x = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
        i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        g = _scene(y, x, t) * (1 + 0.25 * np.sin(17 * x + 5 * t) * np.cos(11 * y))
        g[(x > 0.85) & (y < 0.3)] = 75.0
        g[(i + 2 * j + t) % 13 == 0] = -1.0
        y, x = np.meshgrid((np.arange(ph) + 0.5) / ph, (np.arange(pw) + 0.5) / pw, indexing="ij")
        gts.append(g)
        preds.append((0.3 * _scene(y, x, t) ** 0.95 + 0.15).astype(np.float32))
    return np.stack(gts), np.stack(preds)


def golden_reconstruction(frames=2, h=232, w=240):
    """GT world points ``(F, h, w, 3)`` float32 back-projected from wavy depth maps of cameras ``c2w (F, 4, 4)``,
    a sparse validity mask ``(F, h, w)`` (valid pixels outside the 224 window too), and a prediction in the
    first camera's frame: the GT there under a similarity with a small rotation, plus per-pixel noise and a patch
    of outliers."""
    f = 200.0
    i, j = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    world, valid, pred = [], [], []
    for k in range(frames):
        c2w[k, :3, :3] = _rot([0.2, 1.0, 0.1], 0.3 + 0.15 * k)
        c2w[k, :3, 3] = [0.4 * k - 0.2, 0.1, 0.3 * k + 1.0]
        z = 2.0 + 0.4 * np.sin(j / 25.0 + k) + 0.3 * np.cos(i / 30.0) + 0.002 * (i + j)
        cam = np.stack([(j - w / 2) / f * z, (i - h / 2) / f * z, z], -1)
        world.append(cam @ c2w[k, :3, :3].T + c2w[k, :3, 3])
        valid.append(((i * 7 + j * 3 + 5 * k) % 11 == 0) & ~((i > 150) & (j < 60)))
    world = np.stack(world).astype(np.float32)
    w2c0 = np.linalg.inv(c2w[0])
    in_cam0 = world.astype(np.float64) @ w2c0[:3, :3].T + w2c0[:3, 3]
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    noise = 0.02 * np.stack([np.sin(1.7 * ii + 2.3 * jj), np.cos(2.9 * ii - 1.1 * jj), np.sin(0.37 * ii * jj)], -1)
    noise[(ii < 60) & (jj > 170), 2] += 0.2  # beyond the ICP threshold: outliers
    pred = 0.37 * (in_cam0 @ _rot([1.0, -0.5, 0.3], np.radians(1.5)).T + [0.02, -0.01, 0.03] + noise[None])
    return world, c2w, np.stack(valid), pred.astype(np.float32)


# TTT3R cc6142bd9c15df57817a5c7a4797c163e46fa221 (CUT3R 8bc15dc9: the same metrics code)
REFERENCE_VERSIONS = {"torch": "2.13.0+cpu", "numpy": "2.4.6", "opencv-python-headless": "5.1.0",
                      "open3d": "0.20.0", "scipy": "1.17.1"}
VIDEO_DEPTH_PIXELS = 8119
VIDEO_DEPTH = {
    "scale": {"abs_rel": 0.11356399156814964, "delta_1.25": 0.8950609564781189, "scale": 3.440242530311269,
              "shift": 0.0},
    "scale&shift": {"abs_rel": 0.11182494018998324, "delta_1.25": 0.8997413516044617, "scale": 3.4398985792294843,
                    "shift": -0.04378417723814917},
    "metric": {"abs_rel": 0.7003635899015955, "delta_1.25": 0.0, "scale": 1.0, "shift": 0.0},
}
RECONSTRUCTION = {  # by --voxel-size
    0.0: {"acc": 0.028413665140827476, "acc_med": 0.022617535461481562, "comp": 0.026372542148268587,
          "comp_med": 0.022542299031250344, "nc": 0.9841230395483401, "nc_med": 0.9982479084747325,
          "icp_fitness": 0.9545021438780371, "n_pred": 8396, "n_gt": 8396},
    0.05: {"acc": 0.03097300500053091, "acc_med": 0.024572246858117448, "comp": 0.028148290190956604,
           "comp_med": 0.02402912544233021, "nc": 0.9838997057001238, "nc_med": 0.9984346043061869,
           "icp_fitness": 0.9513856634153893, "n_pred": 6459, "n_gt": 6063},
}


def test_video_depth_matches_reference():
    gt, pred = golden_video_depth()
    r = D.video_depth_metrics(pred, gt, alignments=tuple(VIDEO_DEPTH))
    assert r["pixels"] == VIDEO_DEPTH_PIXELS
    for align, want in VIDEO_DEPTH.items():
        for key in ("abs_rel", "delta_1.25"):
            assert abs(r[align][key] - want[key]) < PRINTED, (align, key, r[align][key], want[key])
        # 10 IRLS steps with weights 1/|residual| amplify the last-ulp gap between torch's and OpenCV's bicubic
        assert r[align]["scale"] == pytest.approx(want["scale"], rel=1e-4), align
        assert r[align]["shift"] == pytest.approx(want["shift"], abs=1e-4), align


@pytest.mark.parametrize("voxel_size", sorted(RECONSTRUCTION))
def test_reconstruction_matches_reference(voxel_size):
    world, c2w, valid, pred = golden_reconstruction()
    w2c0 = np.linalg.inv(c2w[0])
    gt = world.astype(np.float64) @ w2c0[:3, :3].T + w2c0[:3, 3]
    r = P.reconstruction_metrics(pred, gt, valid, voxel_size=voxel_size, c2w0=c2w[0])
    want = RECONSTRUCTION[voxel_size]
    assert (r["n_pred"], r["n_gt"]) == (want["n_pred"], want["n_gt"]), (r["n_pred"], r["n_gt"])
    for key in ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med", "icp_fitness"):
        assert abs(r[key] - want[key]) < PRINTED, (key, r[key], want[key])
        # and far tighter: the same computation, up to the reference's float32 points
        assert abs(r[key] - want[key]) < 1e-5, (key, r[key], want[key])
