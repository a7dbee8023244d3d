"""poserefine: refine the 6D pose of a known object in an RGB-D frame by differentiable rendering (Self6D).

Poses are model-to-camera (``X_cam = R @ X_model + t``), in metres, in the OpenCV camera (x right, y down,
z forward). The public API is importable from here; names load on first use, so ``import poserefine`` stays cheap
(and the CLI can set thread policies before torch starts)::

    from poserefine import BopDataset, Refiner, RefineConfig, read_results_csv

See ``docs/architecture.md`` for the package map and the data path.
"""

from __future__ import annotations

from .lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    # geometry
    "Pose": "geometry.pose",
    "perturb_pose": "geometry.pose",
    # io
    "Frame": "io.frame",
    "load_frame": "io.frame",
    "Mesh": "io.mesh",
    "load_mesh": "io.mesh",
    "BopDataset": "io.bop",
    "PoseEstimate": "io.bop_files",
    "read_results_csv": "io.bop_files",
    "write_results_csv": "io.bop_files",
    "FolderDataset": "io.folder",
    "open_dataset": "io.folder",
    # render
    "Renderer": "render.renderer",
    "RenderMesh": "render.mesh_data",
    # losses
    "LossWeights": "losses.weights",
    "SelfLoss": "losses.self_loss",
    # refine
    "Refiner": "refine.refiner",
    "RefineConfig": "refine.config",
    "RefineResult": "refine.result",
    "StepSchedule": "refine.schedule",
    "GroundTruth": "refine.result",
    "icp_refine": "refine.icp",
    # eval
    "evaluate": "eval.evaluation",
    "summarize": "eval.evaluation",
    "format_table": "eval.evaluation",
    "evaluate_bop19": "eval.average_recall",
    "format_bop19": "eval.evaluation",
    # runs
    "run_batch": "runs.batch",
    "run_study": "runs.study",
    # errors
    "InputError": "errors",
}

__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
