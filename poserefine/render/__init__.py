"""Differentiable mesh renderer (DIB-R semantics as used by Self6D), CPU-first, CUDA-capable.

Approach, in the nvdiffrast spirit of a few orthogonal primitives:

1. :func:`rasterize` -- **visibility, not differentiable.** For every pixel centre ``(u + 0.5, v + 0.5)`` of the
   output window, the nearest front-facing face (z-buffer, back faces culled; faces are CCW from outside, and a face
   is front-facing when its outward normal points to the camera; in the y-down image its projection is clockwise).
   Three backends give the same answer: a pure-torch z-buffer (per-face pixel boxes enumerated in chunks,
   ``scatter_reduce("amin")`` on packed ``(depth bits, face id)`` keys; CPU and CUDA), the same test as one compiled
   loop over faces (numba, :mod:`.cpu_kernels`; CPU, the default there: the fastest, docs/results.md), and Open3D/Embree ray
   casting against a model-frame scene built once per mesh (rays moved into the model frame, so a new pose needs no
   rebuild). ``backend="auto"`` picks the compiled loop on CPU (Open3D, then torch, if numba does not import) and torch
   on CUDA.
2. :func:`fragments` / :func:`interpolate` -- **differentiable shading inputs.** For the covered pixels only (flat
   lists, never pixels x faces), the visible face's projected vertices (:func:`camera_vertices`: every vertex moved
   and projected once per pose, one compiled loop each way on CPU) give screen-space barycentrics
   from edge functions at the pixel centre, made perspective-correct with the vertex depths; depth is
   the perspective-correct camera-space z. Vertex attributes (colours, UVs) are interpolated with these weights, and a
   texture is sampled bilinearly at the interpolated UV (:func:`sample_texture`; the uint8 texture is converted to a
   float tensor once and area-downsampled to at most 1024 texels a side by default). Gradients reach the projected
   vertices, hence R, t and the vertices (on CPU one compiled loop forward and one backward). The colour is flat (no lighting, as Self6D renders); ``shader=`` is the
   place for a lighting term.
3. :func:`soft_silhouette` -- **DIB-R background aggregation.** Covered pixels are 1; a background pixel gets
   ``1 - prod_k (1 - p_k)``, ``p_k = exp(-d_k^2 / sigma) - exp(-9)`` (0 beyond ``3 sqrt(sigma)`` px: the offset makes
   the term fade out instead of jumping at the cut-off), over the silhouette-contour edges ``k``, ``d_k`` the distance
   to the projected edge (= to the contour face carrying it, but at concave corners). DIB-R proper multiplies over
   all faces; the contour edges are the ones that matter for background pixels, and using only them keeps the value
   less dependent on the tessellation. Contour edges join a front face to a back-facing or missing neighbour, found
   on position-welded vertices (textured meshes duplicate vertices at UV seams), with the same front-facing table as
   the culling. The product is accumulated as a ``log(1 - p)`` sum with ``index_add`` over (contour edge, nearby
   background pixel) pairs only, with a hand-written backward; on CPU compiled loops walk those pairs without storing
   them. The product widens with the mesh resolution (many
   short outline edges); ``aggregate="nearest"`` keeps the nearest edge only, a tessellation-independent band.
4. :func:`render` / :func:`render_mesh` / :class:`Renderer` -- the convenience layer returning
   :class:`RenderOutput` (``rgb``, ``depth``, ``soft_mask``, ``hard_mask``, ``face_index``, ``K``).

Conventions: poses are model-to-camera in metres (``X_cam = R X + t``), OpenCV camera, pixel ``(u, v)`` covers
``[u, u + 1) x [v, v + 1)`` (see :mod:`poserefine.geometry`). The output window is either the full image or a crop box
``(x0, y0, w, h)`` rendered at ``S x S``: a crop is a change of K (``geometry.crop_camera``), never an image resize.
**sigma is in squared output-window pixels**; the default :data:`DIBR_SIGMA_PX2` ``= 320^2 / 7000 ~ 14.6`` equals the
official DIB-R ``sigmainv = 7000`` (NDC units) at 640 px width (1 px away -> 0.93, 5 px -> 0.18). It is *not* rescaled
for crops: the silhouette blur is a fixed number of window pixels whatever the crop's zoom, which keeps the gradient
basin the same size in the image the loss sees. Pass ``sigma=DIBR_SIGMA_PX2 * (S / w) ** 2`` for a blur fixed in
full-image pixels instead.

Performance (CPU): the cost is the Embree ray cast plus work linear in the covered pixels and in the contour length
times the band; see ``benchmarks/render.py``. On a machine shared with other busy processes, libgomp's spin-waiting
threads can slow small torch ops by orders of magnitude; ``OMP_WAIT_POLICY=PASSIVE`` (set before torch starts) or
``torch.set_num_threads(1)`` avoids it.
"""

from ..lazy import lazy_exports

_EXPORTS = {
    # name -> the module of this package that defines it (imported when the name is first read)
    "Fragments": "barycentric",
    "fragments": "barycentric",
    "interpolate": "barycentric",
    "DEFAULT_MAX_TEXTURE_SIZE": "mesh_data",
    "RenderMesh": "mesh_data",
    "face_neighbors": "mesh_data",
    "Raycaster": "raster",
    "rasterize": "raster",
    "resolve_backend": "raster",
    "Renderer": "renderer",
    "RenderOutput": "renderer",
    "Shader": "renderer",
    "camera_vertices": "renderer",
    "render": "renderer",
    "render_mesh": "renderer",
    "window_camera": "renderer",
    "DEFAULT_BAND": "silhouette",
    "DIBR_SIGMA_PX2": "silhouette",
    "Aggregate": "silhouette",
    "contour_edges": "silhouette",
    "front_facing": "silhouette",
    "soft_silhouette": "silhouette",
    "sample_texture": "texture",
}

__all__ = [
    "RenderMesh",
    "RenderOutput",
    "Renderer",
    "Shader",
    "Fragments",
    "Raycaster",
    "Aggregate",
    "DIBR_SIGMA_PX2",
    "DEFAULT_BAND",
    "DEFAULT_MAX_TEXTURE_SIZE",
    "render",
    "render_mesh",
    "rasterize",
    "fragments",
    "interpolate",
    "soft_silhouette",
    "contour_edges",
    "front_facing",
    "face_neighbors",
    "sample_texture",
    "resolve_backend",
    "window_camera",
    "camera_vertices",
]

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
