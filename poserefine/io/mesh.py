"""Object meshes: loading PLY/OBJ (vertex colours or a UV texture), unit handling and decimation.

Inside poserefine a mesh is always in **metres** in its model frame. BOP models are in millimetres; the unit is taken
from an explicit argument, or guessed from the extent (with a warning) when the caller says ``"auto"``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from ..errors import InputError, require_file
from .files import atomic_write

Units = Literal["mm", "m", "auto"]
UNITS: tuple[str, ...] = get_args(Units)  # what a caller may say a mesh file's units are

__all__ = ["Mesh", "load_mesh", "save_mesh_ply", "UnitsGuessWarning", "sample_texture_colors", "UNITS"]


class UnitsGuessWarning(UserWarning):
    """The mesh units were guessed from its extent."""


@dataclass
class Mesh:
    """A triangle mesh in metres, model frame.

    Attributes:
        vertices: ``(V, 3)`` float32, metres.
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside (front faces).
        vertex_colors: ``(V, 3)`` float32 in ``[0, 1]`` or None. For a textured mesh these are the texture sampled at
            the vertices' UVs, so that colour-only consumers (and decimated copies) still have appearance.
        uv: ``(V, 2)`` float32 texture coordinates (OBJ convention: origin at the bottom-left of the image) or None.
        texture: ``(H, W, 3)`` uint8 RGB or None (uint8 keeps a 4k texture at 48 MB instead of 200 MB).
        name: a label for messages (usually the file name).
        source: the file it was read from.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray | None = None
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    name: str = "mesh"
    source: str | None = None
    _diameter: float | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        src = self.source or self.name
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3 or len(self.vertices) == 0:
            raise InputError(src, f"mesh has no usable vertices (shape {self.vertices.shape})")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise InputError(src, f"mesh has no triangle faces (faces shape {self.faces.shape})")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise InputError(src, "mesh faces index vertices that do not exist")
        if not np.isfinite(self.vertices).all():
            raise InputError(src, "mesh has non-finite vertex coordinates")
        if self.vertex_colors is not None:
            self.vertex_colors = np.ascontiguousarray(self.vertex_colors, dtype=np.float32)
            if self.vertex_colors.shape != self.vertices.shape:
                raise InputError(src, f"vertex colours have shape {self.vertex_colors.shape}, vertices {self.vertices.shape}")
        if (self.uv is None) != (self.texture is None):
            raise InputError(src, "a UV texture needs both uv coordinates and a texture image")
        if self.uv is not None:
            self.uv = np.ascontiguousarray(self.uv, dtype=np.float32)
            if self.texture.dtype != np.uint8 or self.texture.ndim != 3 or self.texture.shape[2] != 3:
                raise InputError(src, f"texture must be an (H, W, 3) uint8 image, got {self.texture.dtype} {self.texture.shape}")
            if self.uv.shape != (len(self.vertices), 2):
                raise InputError(src, f"uv has shape {self.uv.shape}, expected ({len(self.vertices)}, 2)")

    @property
    def num_faces(self) -> int:
        return int(len(self.faces))

    @property
    def diameter(self) -> float:
        """Largest vertex-to-vertex distance in metres (BOP's ``diameter``), computed on the convex hull."""
        if self._diameter is None:
            self._diameter = _point_set_diameter(self.vertices.astype(np.float64))
        return self._diameter

    @property
    def bbox_corners(self) -> np.ndarray:
        """``(8, 3)`` corners of the axis-aligned bounding box in the model frame, metres."""
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], np.float32)

    def sample_points(self, n: int, seed: int = 0) -> np.ndarray:
        """``(n, 3)`` points sampled uniformly on the surface (area-weighted), metres; deterministic for a seed."""
        rng = np.random.default_rng(seed)
        tri = self.vertices[self.faces].astype(np.float64)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        idx = rng.choice(len(tri), size=n, p=area / area.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        w = np.stack([1 - s, s * (1 - r2), s * r2], 1)
        return np.einsum("nk,nkd->nd", w, tri[idx]).astype(np.float32)

    def decimated(self, target_faces: int) -> "Mesh":
        """A copy simplified to about ``target_faces`` faces (quadric decimation, open3d), keeping vertex colours.

        The UV texture is dropped (its vertex-sampled colours are kept), like the official 5k-face models.
        """
        if target_faces >= self.num_faces:
            return self
        import open3d as o3d

        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.faces.astype(np.int32)),
        )
        if self.vertex_colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(self.vertex_colors.astype(np.float64))
        # Weld UV-seam duplicates first, or the decimator sees open borders along every seam.
        m = m.merge_close_vertices(1e-7)
        m = m.simplify_quadric_decimation(int(target_faces))
        m = m.remove_unreferenced_vertices()
        colors = np.asarray(m.vertex_colors) if m.has_vertex_colors() else None
        return Mesh(
            np.asarray(m.vertices),
            np.asarray(m.triangles),
            vertex_colors=None if colors is None else np.clip(colors, 0, 1),
            name=f"{self.name}@{len(m.triangles)}f",
            source=self.source,
        )


def _point_set_diameter(points: np.ndarray) -> float:
    try:
        from scipy.spatial import ConvexHull

        hull = points[ConvexHull(points).vertices]
    except Exception:  # degenerate (flat) point sets have no 3D hull
        hull = points
    best = 0.0
    for start in range(0, len(hull), 2048):  # chunked: no (N, N) matrix for big hulls
        d = ((hull[start : start + 2048, None, :] - hull[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d.max()))
    return float(np.sqrt(best))


def sample_texture_colors(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup of an ``(H, W, C)`` uint8 texture at OBJ-convention ``(N, 2)`` uv (v up); ``(N, C)`` in [0, 1]."""
    h, w = texture.shape[:2]
    x = np.clip(uv[:, 0] % 1.0 * w - 0.5, 0, w - 1)
    y = np.clip((1.0 - uv[:, 1] % 1.0) * h - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    tex = lambda yy, xx: texture[yy, xx].astype(np.float32) / 255.0  # noqa: E731
    top = tex(y0, x0) * (1 - fx) + tex(y0, x1) * fx
    bottom = tex(y1, x0) * (1 - fx) + tex(y1, x1) * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def _resolve_scale(vertices: np.ndarray, units: Units, path: Path) -> float:
    if units == "mm":
        return 1e-3
    if units == "m":
        return 1.0
    if units != "auto":
        raise InputError(path, f"unknown units {units!r}; use 'mm', 'm' or 'auto'")
    extent = float(np.abs(vertices.max(0) - vertices.min(0)).max())
    # Objects for 6D pose are centimetres to a metre or two: an extent above 5 can only be millimetres.
    guess = "mm" if extent > 5.0 else "m"
    warnings.warn(
        f"{path}: units not given; extent {extent:.3g} suggests {guess} (pass units to be sure)",
        UnitsGuessWarning,
        stacklevel=3,
    )
    return 1e-3 if guess == "mm" else 1.0


def load_mesh(path: str | Path, units: Units = "auto", decimate: int | None = None) -> Mesh:
    """Load a triangle mesh as a :class:`Mesh` in metres.

    Args:
        path: PLY (vertex colours optional) or OBJ/PLY with a UV texture (the texture is kept for lookup and also
            sampled to per-vertex colours).
        units: units of the file: ``"mm"`` (BOP), ``"m"``, or ``"auto"`` to guess from the extent with a warning.
        decimate: if given, simplify to about this many faces (quadric decimation; the official Self6D models have 5k).

    Raises:
        InputError: missing, unreadable or empty file, non-triangle faces.
    """
    import trimesh

    path = require_file(path, "mesh file")
    try:
        loaded = trimesh.load(str(path), process=False, force=None)
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise InputError(path, f"cannot read mesh: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.geometry.values() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise InputError(path, "file holds no triangle mesh")
        loaded = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise InputError(path, f"file holds a {type(loaded).__name__}, not a triangle mesh")
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    faces = np.asarray(loaded.faces)
    if len(vertices) == 0:
        raise InputError(path, "mesh has no vertices")
    if faces.ndim != 2 or len(faces) == 0:
        raise InputError(path, "mesh has no faces (a point cloud is not a mesh)")
    if faces.shape[1] != 3:
        raise InputError(path, f"mesh faces have {faces.shape[1]} corners; only triangles are supported")

    vertex_colors = uv = texture = None
    visual = loaded.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None:
        image = getattr(visual.material, "image", None)
        if image is None and hasattr(visual.material, "baseColorTexture"):
            image = visual.material.baseColorTexture
        if image is not None:
            texture = np.asarray(image.convert("RGB"), dtype=np.uint8)
            uv = np.asarray(visual.uv, dtype=np.float32)
            vertex_colors = sample_texture_colors(texture, uv)
    elif visual.kind == "vertex":
        vertex_colors = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0

    scale = _resolve_scale(vertices, units, path)
    mesh = Mesh(
        vertices * scale, faces, vertex_colors=vertex_colors, uv=uv, texture=texture, name=path.name, source=str(path)
    )
    if decimate is not None:
        mesh = mesh.decimated(decimate)
    return mesh


def save_mesh_ply(mesh: Mesh, path: str | Path) -> Path:
    """Write ``mesh`` atomically as a binary PLY in millimetres (BOP's model unit), vertex colours as uint8 RGBA."""
    import trimesh

    colors = None
    if mesh.vertex_colors is not None:
        alpha = np.full((len(mesh.vertices), 1), 255)
        colors = np.concatenate([np.clip(mesh.vertex_colors * 255 + 0.5, 0, 255), alpha], 1).astype(np.uint8)
    tm = trimesh.Trimesh(mesh.vertices.astype(np.float64) * 1e3, mesh.faces, vertex_colors=colors, process=False)
    return atomic_write(path, lambda tmp: tmp.write_bytes(tm.export(file_type="ply", encoding="binary")))
