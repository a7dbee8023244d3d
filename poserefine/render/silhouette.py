"""DIB-R soft silhouette, evaluated only where it matters: background pixels near the silhouette contour.

DIB-R gives a background pixel the probability ``1 - prod_k (1 - exp(-d_k^2 / sigma))`` of being covered, ``d_k``
the 2D distance from the pixel centre to projected face ``k``; covered pixels have probability 1. Here ``sigma`` is
in **squared output pixels** and the product runs over the **contour edges** only: edges between a front face and a
back-facing (or culled, or missing) one, i.e. the projected outline of the object (outer outline, holes,
self-occluding folds). ``d_k`` is the distance to the edge segment, which for a background pixel is the distance to
the contour face carrying the edge (the face lies on the inner side of it) except in the wedge beyond a concave
corner. Faces further inside the silhouette are further from every background pixel; leaving them out (and
measuring to one segment, not three) keeps the value less dependent on the tessellation than DIB-R's all-faces product
and makes it about three times cheaper. Each edge only touches the background pixels within ``band * sqrt(sigma)`` of
its bounding box (``exp(-9) ~ 1e-4`` at the default ``band = 3``), and the product is accumulated per pixel as a sum
of ``log(1 - p)`` with ``index_add``: memory and time scale with the contour length, never with pixels x faces.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .raster import DEFAULT_NEAR, bbox_pixels, take_rows

__all__ = ["DIBR_SIGMA_PX2", "front_facing", "contour_edges", "soft_silhouette"]

# Official DIB-R: exp(-sigmainv * d_ndc^2) with sigmainv = 7000 and NDC spanning 640 px as [-1, 1] (320 px per unit),
# so sigma = 320^2 / 7000 px^2: 1 px away -> 0.934, 5 px -> 0.181.
DIBR_SIGMA_PX2 = 320.0**2 / 7000.0

# d^2 / sigma floor: a background pixel exactly on a contour edge (a tie lost to the rasterizer) would give
# log(0); the floor caps the factor at log(1e-6) and gives it no gradient.
_MIN_X = 1e-6


def front_facing(verts_cam: Tensor, faces: Tensor, near: float = DEFAULT_NEAR) -> Tensor:
    """Faces whose outward normal points to the camera, all corners beyond ``near``.

    Args:
        verts_cam: ``(B, V, 3)`` camera-frame vertices.
        faces: ``(F, 3)`` int64, counter-clockwise from outside.

    Returns:
        ``(B, F)`` bool.
    """
    if verts_cam.ndim != 3 or verts_cam.shape[2] != 3:
        raise ValueError(f"verts_cam must have shape (B, V, 3), got {tuple(verts_cam.shape)}")
    v = take_rows(verts_cam.detach().transpose(0, 1), faces)  # (F, 3 corners, B, 3)
    n = torch.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], dim=-1)
    front = ((v[:, 0] * n).sum(-1) < 0) & (v[..., 2].min(1).values > near)
    return front.T


def contour_edges(verts_cam: Tensor, faces: Tensor, neighbors: Tensor, near: float = DEFAULT_NEAR) -> Tensor:
    """Edges of front faces whose neighbour across the edge is back-facing, culled or missing.

    Args:
        verts_cam: ``(B, V, 3)``.
        faces: ``(F, 3)``.
        neighbors: ``(F, 3)`` from :func:`~poserefine.render.mesh_data.face_neighbors` (-1 = open border).

    Returns:
        ``(B, F, 3)`` bool; ``[b, f, k]`` is edge ``(faces[f, k], faces[f, (k + 1) % 3])``. Each contour edge is
        reported once, by its front face.
    """
    if neighbors.shape != faces.shape:
        raise ValueError(f"neighbors must have shape {tuple(faces.shape)}, got {tuple(neighbors.shape)}")
    front = front_facing(verts_cam, faces, near)
    padded = torch.cat([front, torch.zeros_like(front[:, :1])], 1)  # neighbour -1 reads the appended False column
    nb_front = padded[:, neighbors]
    return front[..., None] & ~nb_front


def _bg_pixels_in_boxes(
    background: Tensor, box_batch: Tensor, u0: Tensor, u1: Tensor, v0: Tensor, v1: Tensor
) -> tuple[Tensor, Tensor]:
    """All (box, background pixel) pairs with the pixel inside box ``[u0, u1) x [v0, v1)`` of image ``box_batch``.

    Enumerates box rows, then reads each row's background pixels in ``[u0, u1)`` as a contiguous run of the row-major
    list of background pixels (an exclusive prefix count gives the run), so covered pixels are never visited: a
    contour face's box is about half inside the silhouette.

    Args:
        background: ``(B, H, W)`` bool.
        box_batch, u0, u1, v0, v1: ``(M,)`` int64 boxes.

    Returns:
        ``(box, pixel)``: ``(P,)`` box ids and flat pixel indices into ``B * H * W``.
    """
    B, H, W = background.shape
    flat = background.reshape(-1)
    bg_list = torch.nonzero(flat).squeeze(1)
    before = torch.zeros(flat.numel() + 1, dtype=torch.int64, device=flat.device)
    torch.cumsum(flat, 0, out=before[1:])
    row_box, _, row = bbox_pixels(torch.zeros_like(u0), torch.ones_like(u0), v0, v1)
    row_start = (take_rows(box_batch, row_box) * H + row) * W
    first = take_rows(before, row_start + take_rows(u0, row_box))
    count = take_rows(before, row_start + take_rows(u1, row_box)) - first
    total = int(count.sum())
    run = torch.repeat_interleave(torch.arange(len(count), device=flat.device), count, output_size=total)
    offset = torch.arange(total, device=flat.device) - take_rows(torch.cumsum(count, 0) - count, run)
    return take_rows(row_box, run), take_rows(bg_list, take_rows(first, run) + offset)


class _EdgeLogQ(torch.autograd.Function):
    """``log(1 - exp(-d^2 / sigma))`` for (segment, pixel) pairs, ``d`` the pixel-to-segment distance.

    Hand-written backward: autograd would keep a dozen intermediates per pair for hundreds of thousands of pairs,
    while the closest point is all the backward needs: for ``d = p - ((1 - s) a + s b)``, ``d(d^2)/da = -2 (1 - s) d``
    and ``d(d^2)/db = -2 s d`` (``s`` is stationary or clamped, so its own derivative drops out). Pairs farther than
    ``band * sqrt(sigma)`` contribute 0 and no gradient.
    """

    @staticmethod
    def forward(ctx, seg: Tensor, pair_seg: Tensor, px: Tensor, py: Tensor, sigma: float, band: float) -> Tensor:
        a, e = seg[:, 0], seg[:, 1] - seg[:, 0]
        inv_len2 = (e * e).sum(1, keepdim=True).clamp_(min=1e-12).reciprocal_()
        # one gather of a per-segment table, then contiguous columns
        table = take_rows(torch.cat([a, e, inv_len2], 1), pair_seg).T.contiguous()
        ax, ay, ex, ey, il = table.unbind(0)
        wx = px - ax
        wy = py - ay
        s = (wx * ex + wy * ey).mul_(il).clamp_(0.0, 1.0)
        wx.sub_(s * ex)
        wy.sub_(s * ey)
        x = (wx * wx + wy * wy).mul_(1.0 / sigma)
        keep = x < band * band
        live = keep & (x > _MIN_X)
        x.clamp_(min=_MIN_X)
        em1 = torch.expm1(x.neg())  # exp(-x) - 1 = -(1 - p)
        log_q = torch.log(em1.neg_()).masked_fill_(~keep, 0.0)
        # d log_q / d d^2 = p / (sigma (1 - p)) = 1 / (sigma expm1(x))
        coef = torch.expm1(x).mul_(sigma).reciprocal_().masked_fill_(~live, 0.0)
        ctx.save_for_backward(pair_seg, s, wx, wy, coef)
        ctx.n_seg = seg.shape[0]
        return log_q

    @staticmethod
    def backward(ctx, grad: Tensor):
        pair_seg, s, dx, dy, coef = ctx.saved_tensors
        g = (grad * coef).mul_(-2.0)
        gd = torch.stack([g * dx, g * dy], 1)
        rows = torch.cat([pair_seg * 2, pair_seg * 2 + 1])
        vals = torch.cat([gd * (1.0 - s)[:, None], gd * s[:, None]])
        grad_seg = torch.zeros(ctx.n_seg * 2, 2, dtype=grad.dtype, device=grad.device).index_add_(0, rows, vals)
        return grad_seg.reshape(ctx.n_seg, 2, 2), None, None, None, None, None


def soft_silhouette(
    xy: Tensor,
    faces: Tensor,
    contour: Tensor,
    face_index: Tensor,
    sigma: float = DIBR_SIGMA_PX2,
    band: float = 3.0,
) -> Tensor:
    """DIB-R soft silhouette: 1 on covered pixels, ``1 - prod_k (1 - exp(-d_k^2 / sigma))`` on background pixels.

    Args:
        xy: ``(B, V, 2)`` projected vertices in window pixels (differentiable).
        faces: ``(F, 3)``.
        contour: ``(B, F, 3)`` bool edges entering the product (see :func:`contour_edges`).
        face_index: ``(B, H, W)`` hard visibility; pixels with a face are 1.
        sigma: squared pixels of the output window.
        band: edges are evaluated up to ``band * sqrt(sigma)`` pixels away.

    Returns:
        ``(B, H, W)`` probabilities, differentiable (first order) w.r.t. ``xy``.
    """
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise ValueError(f"xy must have shape (B, V, 2), got {tuple(xy.shape)}")
    B, V, _ = xy.shape
    if contour.shape != (B, faces.shape[0], 3):
        raise ValueError(f"contour must have shape ({B}, {faces.shape[0]}, 3), got {tuple(contour.shape)}")
    if face_index.ndim != 3 or face_index.shape[0] != B:
        raise ValueError(f"face_index must have shape ({B}, H, W), got {tuple(face_index.shape)}")
    if not sigma > 0 or not band > 0:
        raise ValueError(f"sigma and band must be positive, got {sigma}, {band}")
    _, H, W = face_index.shape
    covered = face_index >= 0
    cb, cf, ck = torch.nonzero(contour, as_tuple=True)
    corners = take_rows(faces, cf)
    ends = torch.cat([corners.gather(1, ck[:, None]), corners.gather(1, ((ck + 1) % 3)[:, None])], 1)
    seg = take_rows(xy.reshape(B * V, 2), cb[:, None] * V + ends)  # (M, 2, 2)
    radius = band * math.sqrt(sigma)
    with torch.no_grad():
        lo, hi = seg.min(1).values, seg.max(1).values
        u0 = torch.ceil(lo[:, 0] - radius - 0.5).clamp(0, W).long()
        u1 = (torch.floor(hi[:, 0] + radius - 0.5) + 1).clamp(0, W).long()
        v0 = torch.ceil(lo[:, 1] - radius - 0.5).clamp(0, H).long()
        v1 = (torch.floor(hi[:, 1] + radius - 0.5) + 1).clamp(0, H).long()
        u1, v1 = torch.maximum(u0, u1), torch.maximum(v0, v1)
        pair_seg, pixel = _bg_pixels_in_boxes(~covered, cb, u0, u1, v0, v1)
        in_image = pixel % (H * W)
        py = torch.div(in_image, W, rounding_mode="floor")
        px = (in_image - py * W).to(xy.dtype) + 0.5
        py = py.to(xy.dtype) + 0.5
    log_q = _EdgeLogQ.apply(seg, pair_seg, px, py, float(sigma), float(band))
    log_bg = torch.zeros(B * H * W, dtype=xy.dtype, device=xy.device).index_add(0, pixel, log_q)
    soft_bg = -torch.expm1(log_bg).reshape(B, H, W)
    return torch.where(covered, torch.ones_like(soft_bg), soft_bg)
