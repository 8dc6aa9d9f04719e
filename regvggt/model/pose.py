"""Pose encoding (T, quaternion XYZW, fov_h, fov_w) -> OpenCV world-to-camera extrinsic and pinhole intrinsic."""

from __future__ import annotations

import torch


def quaternion_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion, scalar last (x, y, z, w), any norm -> (..., 3, 3) rotation."""
    x, y, z, w = quat.unbind(-1)
    two_s = 2.0 / (quat * quat).sum(-1)
    m = torch.stack(
        (
            1 - two_s * (y * y + z * z), two_s * (x * y - z * w), two_s * (x * z + y * w),
            two_s * (x * y + z * w), 1 - two_s * (x * x + z * z), two_s * (y * z - x * w),
            two_s * (x * z - y * w), two_s * (y * z + x * w), 1 - two_s * (x * x + y * y),
        ),
        dim=-1,
    )
    return m.reshape(quat.shape[:-1] + (3, 3))


def pose_encoding_to_extrinsic_intrinsic(pose_enc: torch.Tensor, image_hw: tuple[int, int]):
    """pose_enc (..., 9) -> extrinsic (..., 3, 4) world-to-camera [R | T], intrinsic (..., 3, 3).

    ``fy = (H/2) / tan(fov_h/2)``, ``fx = (W/2) / tan(fov_w/2)``, principal point at (W/2, H/2).
    """
    if pose_enc.shape[-1] != 9:
        raise ValueError(f"pose_enc must have 9 values in its last dim, got shape {tuple(pose_enc.shape)}")
    height, width = image_hw
    t, quat, fov_h, fov_w = pose_enc[..., :3], pose_enc[..., 3:7], pose_enc[..., 7], pose_enc[..., 8]
    extrinsic = torch.cat((quaternion_to_matrix(quat), t[..., None]), dim=-1)
    intrinsic = pose_enc.new_zeros(pose_enc.shape[:-1] + (3, 3))
    intrinsic[..., 0, 0] = (width / 2.0) / torch.tan(fov_w / 2.0)
    intrinsic[..., 1, 1] = (height / 2.0) / torch.tan(fov_h / 2.0)
    intrinsic[..., 0, 2] = width / 2.0
    intrinsic[..., 1, 2] = height / 2.0
    intrinsic[..., 2, 2] = 1.0
    return extrinsic, intrinsic
