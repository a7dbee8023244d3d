"""The mesh as the renderer needs it: torch tensors, a float texture, face adjacency, a cached ray-casting scene."""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..io.mesh import Mesh

__all__ = ["RenderMesh", "face_neighbors", "DEFAULT_MAX_TEXTURE_SIZE"]

# A 256 px crop of a 10 cm object never samples a 4k texture finer than 1k texels; 1k keeps the float copy at 12 MB.
DEFAULT_MAX_TEXTURE_SIZE = 1024


def face_neighbors(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Across-edge neighbour of every face edge, on position-welded vertices.

    Textured meshes duplicate vertices at UV seams; welding by exact position makes the seams manifold again, so that
    only true open borders (and non-manifold edges) count as borders.

    Args:
        vertices: ``(V, 3)``.
        faces: ``(F, 3)``.

    Returns:
        ``(F, 3)`` int64: entry ``[f, k]`` is the face across edge ``(faces[f, k], faces[f, (k + 1) % 3])``, or -1 on an
        open border, a degenerate edge, or an edge shared by more than two faces.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"need (V, 3) vertices and (F, 3) faces, got {vertices.shape} and {faces.shape}")
    _, weld = np.unique(vertices, axis=0, return_inverse=True)
    weld = weld.reshape(-1).astype(np.int64)
    fw = weld[faces]
    a = fw.reshape(-1)
    b = fw[:, [1, 2, 0]].reshape(-1)
    n_weld = int(weld.max()) + 1
    key = np.minimum(a, b) * n_weld + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    sk = key[order]
    starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
    sizes = np.diff(np.r_[starts, len(sk)])
    pairs = starts[sizes == 2]
    he0, he1 = order[pairs], order[pairs + 1]
    out = np.full(len(a), -1, np.int64)
    out[he0] = he1 // 3
    out[he1] = he0 // 3
    out[a == b] = -1
    return out.reshape(-1, 3)


@dataclass
class RenderMesh:
    """Render-ready mesh tensors (all on one device).

    Attributes:
        vertices: ``(V, 3)`` float, metres, model frame. May require grad (gradients w.r.t. vertices).
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside.
        vertex_colors: ``(V, 3)`` float in ``[0, 1]`` or None.
        uv: ``(V, 2)`` float, OBJ convention (v up), or None.
        texture: ``(1, 3, Ht, Wt)`` float32 in ``[0, 1]`` or None (converted from uint8 once).
        neighbors: ``(F, 3)`` int64 across-edge neighbours (see :func:`face_neighbors`), for silhouette contours.
    """

    vertices: Tensor
    faces: Tensor
    vertex_colors: Tensor | None = None
    uv: Tensor | None = None
    texture: Tensor | None = None
    neighbors: Tensor | None = None
    _raycaster: object | None = field(default=None, repr=False)
    _raycaster_key: tuple | None = field(default=None, repr=False)
    _planes: tuple[Tensor, Tensor] | None = field(default=None, repr=False)
    _planes_key: tuple | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {tuple(self.vertices.shape)}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {tuple(self.faces.shape)}")
        n_v = self.vertices.shape[0]
        if self.vertex_colors is not None and tuple(self.vertex_colors.shape) != (n_v, 3):
            raise ValueError(f"vertex_colors must have shape ({n_v}, 3), got {tuple(self.vertex_colors.shape)}")
        if (self.uv is None) != (self.texture is None):
            raise ValueError("a texture needs both uv and texture")
        if self.uv is not None and tuple(self.uv.shape) != (n_v, 2):
            raise ValueError(f"uv must have shape ({n_v}, 2), got {tuple(self.uv.shape)}")
        if self.texture is not None and (self.texture.ndim != 4 or self.texture.shape[:2] != (1, 3)):
            raise ValueError(f"texture must have shape (1, 3, Ht, Wt), got {tuple(self.texture.shape)}")
        if self.neighbors is None:
            nb = face_neighbors(self.vertices.detach().cpu().numpy(), self.faces.cpu().numpy())
            self.neighbors = torch.from_numpy(nb).to(self.faces.device)
        elif tuple(self.neighbors.shape) != tuple(self.faces.shape):
            raise ValueError(f"neighbors must have shape {tuple(self.faces.shape)}, got {tuple(self.neighbors.shape)}")

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @classmethod
    def from_mesh(
        cls,
        mesh: Mesh,
        device: torch.device | str | None = None,
        max_texture_size: int | None = DEFAULT_MAX_TEXTURE_SIZE,
    ) -> "RenderMesh":
        """Convert a :class:`~poserefine.io.mesh.Mesh`; the texture is area-downsampled to ``max_texture_size``."""
        dev = torch.device(device) if device is not None else torch.device("cpu")
        colors = None if mesh.vertex_colors is None else torch.from_numpy(mesh.vertex_colors).to(dev)
        uv = texture = None
        if mesh.texture is not None:
            uv = torch.from_numpy(mesh.uv).to(dev)
            texture = texture_tensor(mesh.texture, max_texture_size).to(dev)
        return cls(
            vertices=torch.from_numpy(mesh.vertices).to(dev),
            faces=torch.from_numpy(mesh.faces).to(dev),
            vertex_colors=colors,
            uv=uv,
            texture=texture,
            neighbors=torch.from_numpy(face_neighbors(mesh.vertices, mesh.faces)).to(dev),
        )

    def to(self, device: torch.device | str) -> "RenderMesh":
        """A copy on ``device`` (the ray-casting scene is rebuilt lazily where needed)."""
        mv = lambda x: None if x is None else x.to(device)  # noqa: E731
        return RenderMesh(
            mv(self.vertices), mv(self.faces), mv(self.vertex_colors), mv(self.uv), mv(self.texture), mv(self.neighbors)
        )

    def face_planes(self) -> tuple[Tensor, Tensor]:
        """Model-frame face normals ``(F, 3)`` and plane offsets ``(F,)`` (for culling), cached like the scene."""
        from .raster import face_planes

        v = self.vertices
        key = (v.data_ptr(), v._version, tuple(v.shape), self.faces.data_ptr(), self.faces._version, v.dtype)
        if self._planes is None or self._planes_key != key:
            self._planes = face_planes(v, self.faces)
            self._planes_key = key
        return self._planes

    def raycaster(self):
        """The Open3D ray-casting scene of the model-frame mesh, built once and rebuilt if the vertices change."""
        from .raster import Raycaster

        v = self.vertices
        key = (v.data_ptr(), v._version, tuple(v.shape), self.faces.data_ptr(), self.faces._version)
        if self._raycaster is None or self._raycaster_key != key:
            self._raycaster = Raycaster(v.detach(), self.faces)
            self._raycaster_key = key
        return self._raycaster


def texture_tensor(texture: np.ndarray, max_size: int | None = DEFAULT_MAX_TEXTURE_SIZE) -> Tensor:
    """``(H, W, 3)`` uint8 to ``(1, 3, h, w)`` float32 in [0, 1], area-downsampled so that ``max(h, w) <= max_size``."""
    if texture.ndim != 3 or texture.shape[2] != 3:
        raise ValueError(f"texture must have shape (H, W, 3), got {texture.shape}")
    h, w = texture.shape[:2]
    if max_size is not None and max(h, w) > max_size:
        import cv2

        s = max_size / max(h, w)
        texture = cv2.resize(texture, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    t = torch.from_numpy(np.ascontiguousarray(texture)).permute(2, 0, 1)[None]
    return t.float().div_(255.0).contiguous()


# Meshes are mutable dataclasses (unhashable), so the cache is keyed by identity and cleared when the mesh dies.
_CACHE: dict[tuple, RenderMesh] = {}


def cached_render_mesh(
    mesh: Mesh, device: torch.device | str | None = None, max_texture_size: int | None = DEFAULT_MAX_TEXTURE_SIZE
) -> RenderMesh:
    """:meth:`RenderMesh.from_mesh`, memoised per (mesh object, its arrays, device, texture size).

    The key is object identity: a :class:`Mesh` edited in place (same arrays) keeps its stale render tensors, so
    treat meshes as immutable or build a :class:`RenderMesh` yourself.
    """
    dev = str(torch.device(device) if device is not None else torch.device("cpu"))
    key = (id(mesh), id(mesh.vertices), id(mesh.faces), id(mesh.vertex_colors), id(mesh.texture), dev, max_texture_size)
    hit = _CACHE.get(key)
    if hit is None:
        hit = RenderMesh.from_mesh(mesh, dev, max_texture_size)
        _CACHE[key] = hit
        weakref.finalize(mesh, _CACHE.pop, key, None)
    return hit
