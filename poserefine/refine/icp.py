"""Baseline: point-to-plane ICP (open3d) of the init-visible model surface onto the masked sensor depth.

The source cloud is the model surface visible at the initial pose (its rendered depth, back-projected), the target the
sensor depth inside M^P with estimated normals. Registration runs coarse to fine (correspondence distances 30, 15 and
7.5 mm by default), and the estimated camera-frame correction ``T`` updates the pose: ``[R|t] <- T [R|t]``. This is the
classical depth-only refiner a render-and-compare loss has to beat.
"""

from __future__ import annotations

import numpy as np
import torch

from ..geometry import backproject_depth
from ..io.frame import Frame
from ..io.mesh import Mesh
from ..geometry.pose import Pose
from ..render import render_mesh

__all__ = ["icp_refine"]


def icp_refine(
    frame: Frame,
    mesh: Mesh,
    init_pose: Pose,
    mask: np.ndarray,
    distances_m: tuple[float, ...] = (0.03, 0.015, 0.0075),
    iterations: int = 30,
    voxel_m: float = 0.002,
) -> Pose:
    """ICP-refined pose (model-to-camera, metres); the initial pose when a cloud is empty.

    Args:
        frame: needs depth (metres).
        mask: ``(H, W)`` bool M^P selecting the sensor points.
        distances_m: maximum correspondence distance of each coarse-to-fine stage.
        iterations: ICP iterations per stage.
        voxel_m: voxel size for downsampling both clouds.
    """
    import open3d as o3d

    if frame.depth is None:
        raise ValueError("ICP needs a depth image")
    K = torch.as_tensor(frame.K, dtype=torch.float64)
    with torch.no_grad():
        r = render_mesh(mesh, init_pose.R, init_pose.t, frame.K, frame.width, frame.height)
    src = backproject_depth(r.depth[0].double(), K, r.hard_mask[0]).numpy()
    dst = backproject_depth(torch.as_tensor(frame.depth, dtype=torch.float64), K, torch.as_tensor(mask)).numpy()
    if len(src) < 10 or len(dst) < 10:
        return init_pose
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)).voxel_down_sample(voxel_m)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst)).voxel_down_sample(voxel_m)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel_m, max_nn=30))
    target.orient_normals_towards_camera_location(np.zeros(3))
    T = np.eye(4)
    for dist in distances_m:
        reg = o3d.pipelines.registration.registration_icp(
            source, target, dist, T,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
        )
        T = reg.transformation
    return Pose(T[:3, :3] @ init_pose.R, T[:3, :3] @ init_pose.t + T[:3, 3])
