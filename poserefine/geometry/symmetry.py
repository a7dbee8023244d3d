"""Symmetry transformations of an object model, as bop_toolkit's ``misc.get_symmetry_transformations`` builds them.

A symmetry transformation ``(R_s, t_s)`` acts in the model frame: the model looks the same at the pose ``(R, t)`` and
at ``(R R_s, R t_s + t)`` (poses model-to-camera, metres; OpenCV camera, x right, y down, z forward). The set is the
identity and the discrete symmetries of ``models_info.json`` (4 x 4 matrices), each combined with every rotation of the
discretised continuous symmetries (an axis and a point on it): ``n = ceil(pi / max_sym_disc_step)`` rotations by
``2 pi i / n`` about the axis through the offset, ``t_s = offset - R_s offset``. With the BOP19 step 0.01 that is 315
rotations, so that the vertex furthest from the axis moves at most 0.01 x diameter from one to the next. An object
without symmetries has the identity alone.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np
import torch

from .rotations import rotvec_to_matrix

__all__ = ["MAX_SYM_DISC_STEP", "symmetry_transformations"]

MAX_SYM_DISC_STEP = 0.01  # bop_toolkit's eval_bop19_pose.py


def _continuous_rotations(sym: Mapping, max_sym_disc_step: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``(n, 3, 3)`` rotations and ``(n, 3)`` translations of one continuous symmetry, discretised."""
    axis = np.asarray(sym["axis"], np.float64).reshape(3)
    offset = np.asarray(sym.get("offset", (0.0, 0.0, 0.0)), np.float64).reshape(3)
    n = int(math.ceil(math.pi / max_sym_disc_step))
    angles = (2.0 * math.pi / n) * np.arange(n)
    R = rotvec_to_matrix(torch.from_numpy(angles[:, None] * (axis / np.linalg.norm(axis)))).numpy()
    return R, offset - R @ offset


def symmetry_transformations(
    discrete: Sequence[np.ndarray] = (), continuous: Sequence[Mapping] = (),
    max_sym_disc_step: float = MAX_SYM_DISC_STEP,
) -> tuple[np.ndarray, np.ndarray]:
    """The symmetry transformations of a model, the identity first (bop_toolkit's order).

    Args:
        discrete: 4 x 4 model-frame transformations (translation in metres), as ``ObjectInfo.symmetries_discrete``.
        continuous: ``{"axis": (3,), "offset": (3,) metres}`` entries, as ``ObjectInfo.symmetries_continuous``.
        max_sym_disc_step: the discretisation step of continuous symmetries as a fraction of the diameter.

    Returns:
        ``(R (S, 3, 3), t (S, 3))`` float64, ``t`` in metres.
    """
    disc_R = [np.eye(3)] + [np.asarray(T, np.float64).reshape(4, 4)[:3, :3] for T in discrete]
    disc_t = [np.zeros(3)] + [np.asarray(T, np.float64).reshape(4, 4)[:3, 3] for T in discrete]
    disc = (np.stack(disc_R), np.stack(disc_t))
    if not continuous:
        return disc
    parts = [_continuous_rotations(s, max_sym_disc_step) for s in continuous]
    cont_R, cont_t = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    # every discrete one followed by every continuous one: R = R_c R_d, t = R_c t_d + t_c (discrete-major order)
    R = np.einsum("cij,djk->dcik", cont_R, disc[0]).reshape(-1, 3, 3)
    t = (np.einsum("cij,dj->dci", cont_R, disc[1]) + cont_t[None]).reshape(-1, 3)
    return R, t
