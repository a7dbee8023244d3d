"""Synthetic training images in BOP train format, rendered with :func:`poserefine.render.render_mesh`.

Each image: one to a few objects at random poses (view directions on a part of the view sphere, in-plane rotation,
distance range, centre at a random image position), Lambertian + ambient + Blinn-Phong specular shading under one
random light, a background picture (random crop of a folder's images, or a procedural texture), a depth image (object
depth over a random plane, with an optional sensor-like noise model), optional photometric augmentation.

Output ``ROOT/<split>/<scene:06d>/`` with ``rgb/``, ``depth/``, ``mask/`` (each object rendered alone),
``mask_visib/`` (its visible part), ``scene_gt.json``, ``scene_gt_info.json`` (as bop_toolkit's ``calc_gt_info``)
and ``scene_camera.json``, plus ``ROOT/models/`` (``obj_*.ply`` in mm, ``models_info.json``), so that
``BopDataset(ROOT, split="train_synth")`` and :class:`~poserefine.data.datasets.PoseDataset` read it.

Poses are model-to-camera in the OpenCV camera (x right, y down, z forward); metres here, millimetres in files.
Every image is drawn from its own generator seeded by ``(seed, image index)``: the same arguments give the same bytes,
whatever the number of workers, and a rerun skips the images already written (resume).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import sys
from dataclasses import asdict, dataclass, field, fields, replace
from functools import partial
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
import torch

from ..data.augment import PhotometricAugment
from ..errors import InputError
from ..geometry.pose import Pose
from ..geometry.rotations import rotation_between
from ..io.bop_files import (
    MODELS_INFO, SCENE_CAMERA, SCENE_GT, SCENE_GT_INFO, camera_entry, decode_depth, encode_depth, encode_mask, gt_entry,
    gt_info, image_file_name, mask_file_name, model_file_name, models_info_entry, read_json, read_scene_entries,
    scene_folder_name, write_models_info, write_scene_entries,
)
from ..io.files import atomic_write, atomic_write_image, atomic_write_text
from ..io.mesh import Mesh, load_mesh, save_mesh_ply
from ..render import render_mesh
from ..render.barycentric import Fragments, interpolate
from ..runs.parallel import WorkerSettings, run_tasks
from ..settings import TextForm, range_form, setting

__all__ = [
    "LightingConfig",
    "DepthNoiseConfig",
    "SynthConfig",
    "SynthModel",
    "SceneRender",
    "LIGHTING_PRESETS",
    "DEPTH_NOISE_PRESETS",
    "DEFAULT_K",
    "parse_preset",
    "preset_text",
    "BACKGROUND_DEPTHS",
    "sample_pose",
    "procedural_background",
    "render_scene",
    "write_models",
    "generate",
    "models_from_paths",
]

# LineMOD / YCB-V-like 640x480 camera (the LineMOD intrinsics)
DEFAULT_K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
Range = tuple[float, float]


@dataclass(frozen=True)
class LightingConfig:
    """Shading of the rendered objects; every image draws its values uniformly from these ranges.

    ``colour = albedo * (ambient + diffuse * max(n.l, 0)) * light + specular * max(n.h, 0)^shininess * light``, with
    ``l`` the direction to one light at ``angle_deg`` from the viewing axis (0 = light at the camera) and ``light`` a
    per-channel colour ``1 +- color_jitter``. ``flat`` (ambient 1, no diffuse/specular) is the renderer's flat colour.
    """

    ambient: Range = (0.4, 0.7)
    diffuse: Range = (0.3, 0.7)
    specular: Range = (0.0, 0.2)
    shininess: Range = (5.0, 30.0)
    angle_deg: Range = (0.0, 60.0)
    color_jitter: float = 0.1


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Sensor-like depth noise: ``z + N(0, (sigma + quad * (z - 0.4)^2)^2)`` (Kinect model of Nguyen et al. 2012,
    metres), pixels at depth edges (a jump over ``edge_jump`` m to a 4-neighbour) dropped with ``edge_dropout``
    probability, and a random ``dropout`` fraction of all pixels dropped (0 = no measurement)."""

    sigma: float = 0.0
    quad: float = 0.0
    edge_jump: float = 0.01
    edge_dropout: float = 0.0
    dropout: float = 0.0

    @property
    def active(self) -> bool:
        return self.sigma > 0 or self.quad > 0 or self.edge_dropout > 0 or self.dropout > 0


LIGHTING_PRESETS: dict[str, LightingConfig] = {
    "default": LightingConfig(),
    "flat": LightingConfig(ambient=(1.0, 1.0), diffuse=(0.0, 0.0), specular=(0.0, 0.0), angle_deg=(0.0, 0.0), color_jitter=0.0),
    # a clearly different domain: dark ambient, strong side light, shiny highlights, coloured light
    "harsh": LightingConfig(ambient=(0.05, 0.2), diffuse=(0.8, 1.3), specular=(0.3, 0.8), shininess=(20.0, 80.0),
                            angle_deg=(40.0, 80.0), color_jitter=0.25),
}
DEPTH_NOISE_PRESETS: dict[str, DepthNoiseConfig] = {
    "none": DepthNoiseConfig(),
    "kinect": DepthNoiseConfig(sigma=0.0012, quad=0.0019, edge_jump=0.01, edge_dropout=0.6, dropout=0.01),
    "strong": DepthNoiseConfig(sigma=0.004, quad=0.006, edge_jump=0.01, edge_dropout=0.9, dropout=0.05),
}


def parse_preset(spec: str | None, presets: dict, what: str):
    """``"NAME[,key=value,...]"`` (or only ``key=value`` pairs, on the ``default``/``none`` preset) to a config.

    A range is ``lo:hi`` (or one number for ``lo = hi``), e.g. ``"harsh,ambient=0.1:0.3,specular=0"``.
    """
    base_name = "default" if "default" in presets else "none"
    if not spec:
        return presets[base_name]
    parts = [p.strip() for p in spec.split(",") if p.strip()]
    if parts and "=" not in parts[0]:
        name = parts.pop(0)
        if name not in presets:
            raise InputError(what, f"unknown preset {name!r}; choose from {sorted(presets)}")
        base = presets[name]
    else:
        base = presets[base_name]
    kinds = {f.name: f.type for f in fields(base)}
    changes = {}
    for p in parts:
        key, _, val = p.partition("=")
        key = key.strip().replace("-", "_")
        if key not in kinds:
            raise InputError(what, f"unknown key {key!r}; known: {sorted(kinds)}")
        try:
            nums = [float(v) for v in val.split(":")]
        except ValueError:
            raise InputError(what, f"{key}: expected a number or lo:hi, got {val!r}") from None
        current = getattr(base, key)
        if isinstance(current, tuple):
            changes[key] = (nums[0], nums[-1])
        elif len(nums) != 1:
            raise InputError(what, f"{key} takes one number, got {val!r}")
        else:
            changes[key] = nums[0]
    return replace(base, **changes)


def preset_text(config, presets: dict) -> str:
    """``config`` as :func:`parse_preset` reads it: the name of a preset equal to it, else the ``default``/``none``
    preset's name and the fields that differ from it (``"default,ambient=0.1:0.2"``)."""
    for name, preset in presets.items():
        if preset == config:
            return name
    base_name = "default" if "default" in presets else "none"
    parts = [base_name]
    for f in fields(config):
        value = getattr(config, f.name)
        if value != getattr(presets[base_name], f.name):
            parts.append(f"{f.name}=" + (":".join(map(str, value)) if isinstance(value, tuple) else str(value)))
    return ",".join(parts)


def _preset_form(presets: dict, what: str) -> TextForm:
    """A preset with overrides (:func:`parse_preset`), as a setting's text form."""
    return TextForm(lambda text: parse_preset(text, presets, what), lambda config: preset_text(config, presets),
                    "PRESET[,KEY=VALUE...]")


_RANGE = range_form()
BACKGROUND_DEPTHS = ("plane", "none")


@dataclass(frozen=True)
class SynthConfig:
    """What to render. Distances in metres, angles in degrees.

    Attributes:
        width, height, K: the camera (K ``(3, 3)``, OpenCV).
        distance: object-centre depth range.
        elevation: camera elevation above the model's xy plane (model z up, as BOP models), degrees.
        azimuth: camera azimuth about the model z axis.
        inplane: in-plane rotation about the viewing ray.
        objects_per_image: ``(lo, hi)`` inclusive number of objects per image (drawn with replacement).
        in_view: the object centre is at least ``in_view`` x its projected radius inside the image border
            (0: centre anywhere in the image, 1: the bounding sphere fully inside when it fits).
        lighting, depth_noise: see :class:`LightingConfig`, :class:`DepthNoiseConfig`.
        background_depth: ``"plane"`` (a random tilted plane behind the objects) or ``"none"`` (0 = invalid).
        augment: photometric augmentation of the written RGB (None: none).
        depth_scale: millimetres per depth unit in the written PNGs.
        images_per_scene: images per scene folder (BOP train_pbr uses 1000).
        split: split folder name.
        seed: base seed.
    """

    width: int = setting(640, min=1, help="Image width, pixels.")
    height: int = setting(480, min=1, help="Image height, pixels.")
    K: tuple[float, ...] = tuple(DEFAULT_K.reshape(-1))
    distance: Range = setting((0.4, 1.0), form=_RANGE, help="Object distance range, metres.")
    elevation: Range = setting((-10.0, 80.0), form=_RANGE,
                               help="Camera elevation range above the model's xy plane, degrees.")
    azimuth: Range = setting((0.0, 360.0), form=_RANGE, help="Camera azimuth range about the model z axis, degrees.")
    inplane: Range = setting((-180.0, 180.0), form=_RANGE, help="In-plane rotation range, degrees.")
    objects_per_image: tuple[int, int] = setting((1, 1), form=range_form(int, "N|LO,HI"),
                                                 help="Objects per image: N or lo,hi.")
    in_view: float = setting(0.5, help="Keep the centre this many projected radii inside the border.")
    lighting: LightingConfig = setting(
        factory=LightingConfig, option="light", form=_preset_form(LIGHTING_PRESETS, "lighting"),
        help=f"Lighting preset {sorted(LIGHTING_PRESETS)} with optional overrides, e.g. 'harsh,ambient=0.1:0.2'.")
    depth_noise: DepthNoiseConfig = setting(
        factory=DepthNoiseConfig, form=_preset_form(DEPTH_NOISE_PRESETS, "depth_noise"),
        help=f"Depth noise preset {sorted(DEPTH_NOISE_PRESETS)} with overrides, e.g. 'kinect,dropout=0.05'.")
    background_depth: str = setting("plane", choices=BACKGROUND_DEPTHS,
                                    help="Depth behind the objects: a random tilted plane, or none (no measurement).")
    augment: PhotometricAugment | None = None
    depth_scale: float = setting(0.1, help="Millimetres per depth unit in the PNGs.")
    images_per_scene: int = setting(1000, help="Images per scene folder.")
    split: str = setting("train_synth", help="Split folder to write.")
    seed: int = setting(0, help="Seed of the images' draws (each image's generator is seeded with it and its index).")

    @property
    def K_matrix(self) -> np.ndarray:
        return np.asarray(self.K, np.float64).reshape(3, 3)

    def identity(self) -> dict:
        """Everything that changes the images (for resume checks); JSON-able."""
        d = asdict(self)
        d["augment"] = None if self.augment is None else self.augment.config()
        return d


@dataclass
class SynthModel:
    """One object: its BOP id, the mesh in metres, the source models_info entry (mm) if any, and the file it came
    from (``source_is_bop``: a PLY in mm, copied as is into the output's models/)."""

    obj_id: int
    mesh: Mesh
    info: dict | None = None
    source: Path | None = None
    source_is_bop: bool = False


@dataclass
class SceneRender:
    """One rendered image: ``rgb`` ``(H, W, 3)`` float32, ``depth`` ``(H, W)`` float32 metres (0 = invalid),
    ``masks`` / ``masks_visib`` ``(N, H, W)`` bool (each object alone / its visible part)."""

    rgb: np.ndarray
    depth: np.ndarray
    masks: np.ndarray
    masks_visib: np.ndarray
    obj_ids: list[int] = field(default_factory=list)
    poses: list[Pose] = field(default_factory=list)


# -------------------------------------------------------------------------------------------------------------
# poses
# -------------------------------------------------------------------------------------------------------------


def sample_pose(
    rng: np.random.Generator, mesh: Mesh, K: np.ndarray, width: int, height: int, config: SynthConfig
) -> Pose:
    """A random model-to-camera pose (OpenCV camera, metres) of ``mesh``.

    The camera sits at ``(elevation, azimuth)`` on the model's view sphere looking at the model's bounding-box centre,
    rotated in-plane; the centre is placed at a random pixel and depth (``config.distance``) and the view is kept
    relative to that pixel's ray, so the appearance depends on the sampled view only, not on the image position.
    """
    z = rng.uniform(*config.distance)
    elev, az, roll = (math.radians(rng.uniform(*r)) for r in (config.elevation, config.azimuth, config.inplane))
    to_cam = np.array([math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)])
    forward = -to_cam
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight down/up the z axis
        right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R0 = np.stack([right, down, forward], 0)  # rows: camera axes in the model frame -> model-to-camera
    c, s = math.cos(roll), math.sin(roll)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    radius_px = K[0, 0] * 0.5 * mesh.diameter / z
    mx = min(config.in_view * radius_px, width / 2 - 1)
    my = min(config.in_view * radius_px, height / 2 - 1)
    u, v = rng.uniform(mx, width - mx), rng.uniform(my, height - my)
    ray = np.linalg.solve(K, [u, v, 1.0])
    R = rotation_between(np.array([0.0, 0.0, 1.0]), ray / np.linalg.norm(ray)) @ Rz @ R0
    centre = 0.5 * (mesh.vertices.min(0) + mesh.vertices.max(0)).astype(np.float64)
    return Pose(R, ray * z - R @ centre)


# -------------------------------------------------------------------------------------------------------------
# backgrounds
# -------------------------------------------------------------------------------------------------------------


def _random_colour(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0.0, 1.0, 3).astype(np.float32)


def procedural_background(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A random ``(H, W, 3)`` float32 texture: gradient, multi-scale noise, checker/stripes or blobs (or a mix)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    kind = rng.integers(4)
    if kind == 0:  # linear gradient between two colours
        a = rng.uniform(0, 2 * np.pi)
        s = (xx * np.cos(a) + yy * np.sin(a)) / max(width, height)
        s = (s - s.min()) / max(float(np.ptp(s)), 1e-6)
        img = _random_colour(rng) * (1 - s[..., None]) + _random_colour(rng) * s[..., None]
    elif kind == 1:  # smooth noise at a few scales, coloured
        img = np.zeros((height, width, 3), np.float32)
        for octave in range(3):
            cell = int(rng.integers(4, 64)) >> octave or 1
            small = rng.uniform(0, 1, (height // cell + 2, width // cell + 2, 3)).astype(np.float32)
            img += cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC) / 2**octave
        img = img / 1.75
    elif kind == 2:  # checker or stripes at a random angle and period
        a = rng.uniform(0, np.pi)
        period = rng.uniform(8, 80)
        u = (xx * np.cos(a) + yy * np.sin(a)) / period
        w = (-xx * np.sin(a) + yy * np.cos(a)) / period
        pattern = (np.floor(u) % 2) if rng.random() < 0.5 else (np.floor(u) + np.floor(w)) % 2
        img = np.where(pattern[..., None] > 0, _random_colour(rng), _random_colour(rng))
    else:  # blobs (ellipses) on a plain colour
        img = np.broadcast_to(_random_colour(rng), (height, width, 3)).copy()
        for _ in range(int(rng.integers(5, 30))):
            centre = (int(rng.integers(width)), int(rng.integers(height)))
            axes = (int(rng.integers(5, width // 4)), int(rng.integers(5, height // 4)))
            cv2.ellipse(img, centre, axes, float(rng.uniform(0, 180)), 0, 360, tuple(float(c) for c in _random_colour(rng)), -1)
    if rng.random() < 0.5:  # texture detail on top of any kind
        img = img + rng.normal(0, rng.uniform(0.01, 0.08), img.shape).astype(np.float32)
    return np.clip(img, 0, 1).astype(np.float32)


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def list_backgrounds(folder: str | Path) -> list[Path]:
    """Image files of a folder (recursive), sorted so that a seed picks the same files everywhere."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "background folder not found")
    files = sorted(p for p in folder.rglob("*") if p.suffix.lower() in _IMAGE_SUFFIXES)
    if not files:
        raise InputError(folder, f"no images ({', '.join(_IMAGE_SUFFIXES)}) in the background folder")
    return files


def image_background(rng: np.random.Generator, files: Sequence[Path], width: int, height: int) -> np.ndarray:
    """A random crop (30-100% of the short side, the output's aspect ratio) of a random file, resized, maybe flipped."""
    path = files[int(rng.integers(len(files)))]
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot read background image")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    h, w = img.shape[:2]
    scale = rng.uniform(0.3, 1.0) * min(w / width, h / height)
    cw, ch = max(1, int(width * scale)), max(1, int(height * scale))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    crop = cv2.resize(img[y0 : y0 + ch, x0 : x0 + cw], (width, height), interpolation=cv2.INTER_AREA if scale > 1 else cv2.INTER_LINEAR)
    if rng.random() < 0.5:
        crop = crop[:, ::-1]
    return np.ascontiguousarray(crop, np.float32)


def plane_depth(rng: np.random.Generator, K: np.ndarray, width: int, height: int, z_ref: float) -> np.ndarray:
    """``(H, W)`` depth of a random plane through ``(0, 0, z_ref)`` tilted up to 50 degrees (0 where not seen)."""
    tilt = math.radians(rng.uniform(0, 50))
    phi = rng.uniform(0, 2 * np.pi)
    n = np.array([math.sin(tilt) * math.cos(phi), math.sin(tilt) * math.sin(phi), -math.cos(tilt)])
    u = (np.arange(width) + 0.5 - K[0, 2]) / K[0, 0]
    v = (np.arange(height) + 0.5 - K[1, 2]) / K[1, 1]
    denom = n[0] * u[None, :] + n[1] * v[:, None] + n[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (n[2] * z_ref) / denom
    return np.where((z > 0.05) & (z < 6.0), z, 0.0).astype(np.float32)


def add_depth_noise(depth: np.ndarray, rng: np.random.Generator, cfg: DepthNoiseConfig) -> np.ndarray:
    """Apply :class:`DepthNoiseConfig` to a ``(H, W)`` metre depth (0 stays 0)."""
    if not cfg.active:
        return depth
    valid = depth > 0
    out = depth.copy()
    sigma = cfg.sigma + cfg.quad * (depth - 0.4) ** 2
    out = np.where(valid, out + rng.normal(0, 1, depth.shape).astype(np.float32) * sigma, 0).astype(np.float32)
    if cfg.edge_dropout > 0:
        pad = np.pad(depth, 1, mode="edge")
        jump = np.zeros_like(depth, bool)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            jump |= np.abs(pad[dy : dy + depth.shape[0], dx : dx + depth.shape[1]] - depth) > cfg.edge_jump
        out[jump & (rng.random(depth.shape) < cfg.edge_dropout)] = 0
    if cfg.dropout > 0:
        out[rng.random(depth.shape) < cfg.dropout] = 0
    return np.maximum(out, 0).astype(np.float32)


# -------------------------------------------------------------------------------------------------------------
# rendering
# -------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Light:
    """One image's light: direction ``(3,)`` towards the light (camera frame), colour ``(3,)`` and the weights."""

    direction: np.ndarray
    color: np.ndarray
    ambient: float
    diffuse: float
    specular: float
    shininess: float


def sample_light(rng: np.random.Generator, cfg: LightingConfig) -> Light:
    a = math.radians(rng.uniform(*cfg.angle_deg))
    phi = rng.uniform(0, 2 * np.pi)
    direction = np.array([math.sin(a) * math.cos(phi), math.sin(a) * math.sin(phi), -math.cos(a)])
    color = 1.0 + rng.uniform(-cfg.color_jitter, cfg.color_jitter, 3)
    return Light(direction, color, rng.uniform(*cfg.ambient), rng.uniform(*cfg.diffuse), rng.uniform(*cfg.specular),
                 rng.uniform(*cfg.shininess))


_NORMALS: dict[int, tuple[Mesh, torch.Tensor]] = {}


def vertex_normals(mesh: Mesh) -> torch.Tensor:
    """``(V, 3)`` float32 area-weighted unit vertex normals in the model frame (cached per mesh object)."""
    hit = _NORMALS.get(id(mesh))
    if hit is not None and hit[0] is mesh:
        return hit[1]
    tri = mesh.vertices[mesh.faces].astype(np.float64)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 x area: area weighting for free
    vn = np.zeros_like(mesh.vertices, np.float64)
    for k in range(3):
        np.add.at(vn, mesh.faces[:, k], fn)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    out = torch.from_numpy(vn.astype(np.float32))
    _NORMALS[id(mesh)] = (mesh, out)
    return out


def make_shader(normals: torch.Tensor, R: np.ndarray, light: Light):
    """A :data:`~poserefine.render.Shader` for one pose (``R`` model-to-camera): ambient + Lambert + Blinn-Phong."""
    Rt = torch.as_tensor(R, dtype=torch.float32)
    l_dir = torch.as_tensor(light.direction, dtype=torch.float32)
    l_col = torch.as_tensor(light.color, dtype=torch.float32)

    def shader(color: torch.Tensor, frags: Fragments, verts_cam: torch.Tensor) -> torch.Tensor:
        dtype, dev = color.dtype, color.device
        n = interpolate(normals.to(dev, dtype), frags) @ Rt.to(dev, dtype).T
        n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-9)
        p = interpolate(verts_cam, frags)
        view = -p / p.norm(dim=1, keepdim=True).clamp_min(1e-9)
        # smooth normals can turn away from the viewer near the silhouette; shade the side that is seen
        n = torch.where((n * view).sum(1, keepdim=True) < 0, -n, n)
        l = l_dir.to(dev, dtype)
        ndl = (n @ l).clamp_min(0)[:, None]
        h = l + view
        h = h / h.norm(dim=1, keepdim=True).clamp_min(1e-9)
        spec = (n * h).sum(1, keepdim=True).clamp_min(0) ** light.shininess
        c = l_col.to(dev, dtype)
        return (color * (light.ambient + light.diffuse * ndl) * c + light.specular * spec * c).clamp(0, 1)

    return shader


def _render_alone(mesh: Mesh, pose: Pose, K: np.ndarray, width: int, height: int, light: Light, device):
    """Object rendered alone: ``(mask (H, W) bool, depth (H, W) m or inf, rgb (H, W, 3))``, in the full image.

    Only the window of the projected bounding box is rendered (a crop at scale 1 is the same pixels).
    """
    corners = mesh.bbox_corners.astype(np.float64) @ pose.R.T + pose.t
    mask = np.zeros((height, width), bool)
    depth = np.full((height, width), np.inf, np.float32)
    rgb = np.zeros((height, width, 3), np.float32)
    if (corners[:, 2] <= 0.01).any():
        return mask, depth, rgb
    uv = corners @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    x0, y0 = max(0, int(np.floor(uv[:, 0].min())) - 1), max(0, int(np.floor(uv[:, 1].min())) - 1)
    x1, y1 = min(width, int(np.ceil(uv[:, 0].max())) + 1), min(height, int(np.ceil(uv[:, 1].max())) + 1)
    if x1 <= x0 or y1 <= y0:
        return mask, depth, rgb
    w, h = x1 - x0, y1 - y0
    shader = make_shader(vertex_normals(mesh), pose.R, light)
    with torch.no_grad():
        out = render_mesh(mesh, pose.R, pose.t, K, width, height, crop=(x0, y0, w, h), size=(w, h), shader=shader,
                          device=device, band=0.5)
    m = out.hard_mask[0].cpu().numpy()
    mask[y0:y1, x0:x1] = m
    depth[y0:y1, x0:x1] = np.where(m, out.depth[0].cpu().numpy(), np.inf)
    rgb[y0:y1, x0:x1] = out.rgb[0].permute(1, 2, 0).cpu().numpy()
    return mask, depth, rgb


def render_scene(
    meshes: Sequence[Mesh],
    poses: Sequence[Pose],
    K: np.ndarray,
    width: int,
    height: int,
    background: np.ndarray,
    light: Light | None = None,
    background_depth: np.ndarray | None = None,
    device: str | torch.device | None = None,
) -> SceneRender:
    """Render objects at model-to-camera poses (OpenCV camera, metres) over a background, with occlusion.

    Args:
        meshes, poses: one pose per mesh.
        K: ``(3, 3)``.
        background: ``(H, W, 3)`` float32 RGB.
        light: shading (None: flat albedo).
        background_depth: ``(H, W)`` metres behind the objects (None: 0 = invalid).

    Returns:
        :class:`SceneRender`: noise-free depth; ``masks[k]`` the object alone, ``masks_visib[k]`` its visible part.
    """
    if background.shape != (height, width, 3):
        raise ValueError(f"background must be ({height}, {width}, 3), got {background.shape}")
    light = light or Light(np.array([0, 0, -1.0]), np.ones(3), 1.0, 0.0, 0.0, 1.0)
    n = len(meshes)
    masks = np.zeros((n, height, width), bool)
    depths = np.full((n, height, width), np.inf, np.float32)
    rgbs = np.zeros((n, height, width, 3), np.float32)
    for k, (mesh, pose) in enumerate(zip(meshes, poses)):
        masks[k], depths[k], rgbs[k] = _render_alone(mesh, pose, K, width, height, light, device)
    rgb = background.astype(np.float32).copy()
    depth = (np.zeros((height, width), np.float32) if background_depth is None else background_depth.astype(np.float32).copy())
    if n == 0:
        return SceneRender(rgb, depth, masks, masks.copy())
    nearest = depths.argmin(0)
    zmin = np.take_along_axis(depths, nearest[None], 0)[0]
    covered = np.isfinite(zmin)
    visib = masks & (np.arange(n)[:, None, None] == nearest[None]) & covered[None]
    rgb[covered] = np.take_along_axis(rgbs, nearest[None, ..., None], 0)[0][covered]
    depth[covered] = zmin[covered]
    return SceneRender(rgb, depth, masks, visib)


# -------------------------------------------------------------------------------------------------------------
# writing a run
# -------------------------------------------------------------------------------------------------------------


def write_models(models: Sequence[SynthModel], models_dir: str | Path) -> Path:
    """Write ``obj_{id:06d}.ply`` (mm; a source PLY is copied as is) and ``models_info.json`` (diameter, min/size,
    symmetries kept from the source models_info)."""
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    info = {}
    for m in models:
        dst = models_dir / model_file_name(m.obj_id)
        if m.source_is_bop and m.source is not None:
            if m.source.resolve() != dst.resolve():
                atomic_write(dst, lambda tmp, src=m.source: shutil.copyfile(src, tmp))
        else:
            save_mesh_ply(m.mesh, dst)
        info[str(m.obj_id)] = models_info_entry(m.mesh.vertices, m.mesh.diameter, m.info)
    write_models_info(models_dir, info)
    return models_dir


def _image_task(index: int, models: Sequence[SynthModel], cfg: SynthConfig, backgrounds: Sequence[Path], device) -> SceneRender:
    """Image ``index`` of a run: everything drawn from ``default_rng((seed, index))``."""
    rng = np.random.default_rng([cfg.seed, index])
    K, W, H = cfg.K_matrix, cfg.width, cfg.height
    lo, hi = cfg.objects_per_image
    n = int(rng.integers(lo, hi + 1))
    chosen = [models[int(rng.integers(len(models)))] for _ in range(n)]
    poses = [sample_pose(rng, m.mesh, K, W, H, cfg) for m in chosen]
    light = sample_light(rng, cfg.lighting)
    bg = image_background(rng, backgrounds, W, H) if backgrounds else procedural_background(rng, W, H)
    bg_depth = None
    if cfg.background_depth == "plane":
        z_far = max((p.t[2] for p in poses), default=cfg.distance[1])
        bg_depth = plane_depth(rng, K, W, H, z_far + rng.uniform(0.05, 0.4))
    scene = render_scene([m.mesh for m in chosen], poses, K, W, H, bg, light, bg_depth, device)
    scene.depth = add_depth_noise(scene.depth, rng, cfg.depth_noise)
    if cfg.augment is not None:
        scene.rgb = cfg.augment(scene.rgb, rng)
    scene.obj_ids, scene.poses = [m.obj_id for m in chosen], poses
    return scene


def _write_image(index: int, models, cfg: SynthConfig, backgrounds, device, split_dir: Path) -> tuple[int, int, dict]:
    """Render and write image ``index``; returns ``(scene_id, im_id, {"gt", "gt_info", "camera"})`` JSON entries."""
    scene_id, im_id = divmod(index, cfg.images_per_scene)
    s = _image_task(index, models, cfg, backgrounds, device)
    sdir = split_dir / scene_folder_name(scene_id)
    rgb8 = np.clip(s.rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    atomic_write_image(sdir / "rgb" / image_file_name(im_id), cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR))
    raw_depth = encode_depth(s.depth, cfg.depth_scale)
    atomic_write_image(sdir / "depth" / image_file_name(im_id), raw_depth)
    written_depth = decode_depth(raw_depth, cfg.depth_scale)
    gts, infos = [], []
    for k, (obj_id, pose) in enumerate(zip(s.obj_ids, s.poses)):
        name = mask_file_name(im_id, k)
        atomic_write_image(sdir / "mask" / name, encode_mask(s.masks[k]))
        atomic_write_image(sdir / "mask_visib" / name, encode_mask(s.masks_visib[k]))
        gts.append(gt_entry(obj_id, pose))
        infos.append(gt_info(s.masks[k], s.masks_visib[k], written_depth))
    return scene_id, im_id, {"gt": gts, "gt_info": infos, "camera": camera_entry(cfg.K_matrix, cfg.depth_scale)}


# worker-process state: each worker gets the models once, in the initializer, not with every image
_WORKER: dict = {}


def _worker_init(models, cfg, backgrounds, device, split_dir) -> None:
    _WORKER.update(models=models, cfg=cfg, backgrounds=backgrounds, device=device, split_dir=split_dir)


def _worker_run(index: int):
    w = _WORKER
    return _write_image(index, w["models"], w["cfg"], w["backgrounds"], w["device"], w["split_dir"])


class _SceneRecords:
    """The scene_gt / scene_gt_info / scene_camera entries of a run: read back for resume, rewritten as images finish.

    An image counts as done once scene_camera.json records it (the JSONs are written after the images).
    """

    FILES = {"gt": SCENE_GT, "gt_info": SCENE_GT_INFO, "camera": SCENE_CAMERA}

    def __init__(self, split_dir: Path, images_per_scene: int):
        self.split_dir, self.images_per_scene = split_dir, images_per_scene
        self.scenes: dict[int, dict[str, dict]] = {}
        self.dirty: set[int] = set()

    def _scene(self, scene_id: int) -> dict[str, dict]:
        if scene_id not in self.scenes:
            sdir = self.split_dir / scene_folder_name(scene_id)
            try:
                self.scenes[scene_id] = {k: read_scene_entries(sdir / name) for k, name in self.FILES.items()}
            except (InputError, ValueError) as exc:
                raise InputError(sdir, f"unreadable scene files from an earlier run ({exc}); delete the scene folder "
                                       "to redo it") from exc
        return self.scenes[scene_id]

    def todo(self, n_images: int) -> list[int]:
        """The image indices below ``n_images`` not recorded yet."""
        per_scene = self.images_per_scene
        return [i for i in range(n_images) if i % per_scene not in self._scene(i // per_scene)["camera"]]

    def record(self, scene_id: int, im_id: int, entries: dict) -> None:
        for k in self.FILES:
            self._scene(scene_id)[k][im_id] = entries[k]
        self.dirty.add(scene_id)

    def flush(self) -> None:
        for scene_id in sorted(self.dirty):
            sdir = self.split_dir / scene_folder_name(scene_id)
            for k, name in self.FILES.items():
                write_scene_entries(sdir / name, self.scenes[scene_id][k])
        self.dirty.clear()


def _check_inputs(models: Sequence[SynthModel], n_images: int, config: SynthConfig) -> None:
    if not models:
        raise InputError("models", "no model given")
    ids = [m.obj_id for m in models]
    if len(set(ids)) != len(ids):
        raise InputError("obj_ids", f"object ids must be unique, got {ids}")
    if n_images < 0:
        raise InputError("n_images", "must be >= 0")
    lo, hi = config.objects_per_image
    if not 1 <= lo <= hi:
        raise InputError("objects_per_image", f"expected 1 <= lo <= hi, got {lo},{hi}")
    if config.distance[0] <= 0 or config.distance[1] < config.distance[0]:
        raise InputError("distance", f"expected 0 < near <= far metres, got {config.distance}")
    if config.background_depth not in BACKGROUND_DEPTHS:
        raise InputError("background_depth", f"expected 'plane' or 'none', got {config.background_depth!r}")


def _start_run(models: Sequence[SynthModel], out_root: Path, config: SynthConfig, bg_files: Sequence[Path]) -> Path:
    """Check that an earlier run in ``out_root`` had the same arguments, write ``models/`` and the run's identity;
    returns the split folder."""
    split_dir = out_root / config.split
    identity = {"config": config.identity(), "obj_ids": [m.obj_id for m in models],
                "models": [str(m.source or m.mesh.name) for m in models], "backgrounds": [str(p) for p in bg_files]}
    ident_path = split_dir / "synth_config.json"
    if ident_path.exists():
        previous = json.loads(ident_path.read_text())
        if previous != json.loads(json.dumps(identity)):
            raise InputError(ident_path, "an earlier run used other arguments; rerun with the same ones or use another "
                                         "out_root")
    write_models(models, out_root / "models")
    atomic_write_text(ident_path, json.dumps(identity, indent=1) + "\n")
    return split_dir


def generate(
    models: Sequence[SynthModel],
    out_root: str | Path,
    n_images: int,
    config: SynthConfig = SynthConfig(),
    backgrounds: str | Path | None = None,
    workers: int = WorkerSettings.workers,
    device: str | torch.device | None = None,
    progress: bool = True,
    flush_every: int = 50,
) -> dict:
    """Render ``n_images`` training images into the BOP dataset ``out_root`` (split ``config.split``).

    Poses are model-to-camera (OpenCV camera); files are in BOP units (mm, depth x depth_scale). Rerunning with the
    same arguments skips images already recorded in scene_camera.json (and more images extend a run); other arguments
    raise :class:`InputError` (use another ``out_root``). ``workers > 1`` renders in that many processes of one
    thread each; the bytes written are the same.

    Returns:
        ``{"written": int, "skipped": int, "split_dir": Path, "seconds": float}``.
    """
    import time

    from tqdm import tqdm

    _check_inputs(models, n_images, config)
    bg_files = list_backgrounds(backgrounds) if backgrounds is not None else []
    split_dir = _start_run(models, Path(out_root), config, bg_files)
    records = _SceneRecords(split_dir, config.images_per_scene)
    todo = records.todo(n_images)
    done = 0

    def on_result(index: int, result) -> None:
        nonlocal done
        if isinstance(result, BaseException):
            raise result  # a failed image stops the run (what is done so far is kept)
        records.record(*result)
        bar.update(1)
        done += 1
        if done % flush_every == 0:
            records.flush()

    workers = workers if len(todo) > 1 else 1
    # in this process: the caller's thread count; in workers: one thread each
    threads = 1 if workers > 1 else torch.get_num_threads()
    start = time.perf_counter()
    bar = tqdm(total=len(todo), desc="rendering", unit="img", disable=not progress, file=sys.stderr)
    try:
        run_tasks(todo, _worker_run, on_result, workers=max(workers, 1), threads=threads,
                  initializer=partial(_worker_init, list(models), config, bg_files, device, split_dir))
    finally:
        records.flush()  # keep what was rendered, even after Ctrl-C
        bar.close()
        _WORKER.clear()
    return {"written": len(todo), "skipped": n_images - len(todo), "split_dir": split_dir,
            "seconds": time.perf_counter() - start}


def models_from_paths(
    paths: Iterable[str | Path],
    obj_ids: Sequence[int] | None = None,
    units: str = "auto",
    models_info: str | Path | None = None,
    only: Sequence[int] | None = None,
) -> list[SynthModel]:
    """Models from mesh files and/or BOP model folders (``models_info.json`` + ``obj_*.ply`` in mm).

    Mesh files get ids from ``obj_ids``, else from an ``obj_NNNNNN`` file name, else 1, 2...; their models_info entry
    (symmetries, diameter) comes from ``models_info`` when it lists the id. ``only`` filters by id.
    """
    extra_info = {}
    if models_info is not None:
        extra_info = read_json(models_info, MODELS_INFO)
    out: list[SynthModel] = []
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            if not (p / MODELS_INFO).is_file():
                raise InputError(p, "a model folder needs models_info.json (BOP models dir)")
            info = read_json(p / MODELS_INFO, MODELS_INFO)
            for key in sorted(info, key=int):
                oid = int(key)
                if only is not None and oid not in only:
                    continue
                src = p / model_file_name(oid)
                out.append(SynthModel(oid, load_mesh(src, units="mm"), info[key], src, source_is_bop=True))
        elif p.is_file():
            files.append(p)
        else:
            raise InputError(p, "model file or folder not found")
    if obj_ids is not None and len(obj_ids) != len(files):
        raise InputError("obj_ids", f"{len(obj_ids)} ids for {len(files)} mesh files")
    for k, p in enumerate(files):
        if obj_ids is not None:
            oid = int(obj_ids[k])
        else:
            m = re.search(r"obj_0*(\d+)", p.stem)
            oid = int(m.group(1)) if m else k + 1
        if only is not None and oid not in only:
            continue
        is_bop = p.suffix.lower() == ".ply" and units == "mm"
        out.append(SynthModel(oid, load_mesh(p, units=units), extra_info.get(str(oid)), p, source_is_bop=is_bop))
    if not out:
        raise InputError("models", "no model selected")
    return out
