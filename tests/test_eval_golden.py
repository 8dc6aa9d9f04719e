"""Our ATE / RPE against evo's on a small synthetic trajectory, with the protocol's flags (CUT3R / TTT3R's
``eval_metrics``: ``ape``/``rpe`` with ``align=True, correct_scale=True``, RPE ``delta=1`` frame, all pairs).

The expected numbers were computed once with evo (version below) in a throwaway environment; only the numbers
are kept here. A drift beyond the paper's last printed digit (3 decimals) fails."""

import numpy as np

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
