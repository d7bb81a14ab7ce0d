"""Synthetic rectified stereo with exact ground truth: driving-like layered scenes (no ROS, no model).

A scene is a set of textured planar shapes seen by a rectified pinhole pair (left camera at the
origin, right camera ``baseline`` metres along +x, y down, z forward): a road plane with lane
markings, walls of houses, verges, a far sky plane, and upright objects (rectangles, ellipses,
polygons) and thin poles at many depths. Each view is ray cast and composed with a z-buffer, so
occlusions are exact, and both views sample the same texture at the same 3D point, so
``left(x, y) = right(x - d, y)`` wherever the point is visible in both. Textures are real
photographs (:mod:`~hsm_ros.datasets.textures`: scikit-image's, and a texture library's where one
is in use), sampled from a mip-map level matched to each pixel's footprint. Deterministic given a seed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .frame import Frame
from .textures import ROAD_TEXTURE, VERGE_TEXTURE, WALL_TEXTURE, object_textures, texture_path

CAMERA_HEIGHT_M = 1.6
SKY_DEPTH_M = 5000.0
MIP_LEVELS = 6


@dataclass(frozen=True)
class Surface:
    """A textured planar shape: origin, two in-plane unit axes, a shape test in plane coordinates."""

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    texture: str
    texel_m: float
    shape: str = "rectangle"  # rectangle (infinite extent: a plane), ellipse, polygon
    extent: tuple[float, float] = (math.inf, math.inf)  # half sizes along u and v
    polygon: np.ndarray | None = None  # (K, 2) convex, counter-clockwise, in (u, v)
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    lanes: bool = False


@dataclass
class Scene:
    """A driving-like scene; :meth:`render` gives the frame with the left camera at ``z``."""

    surfaces: list[Surface] = field(default_factory=list)

    def render(self, *, width: int, height: int, focal_length: float, baseline: float, z: float = 0.0,
               noise: float = 0.0, seed: int = 0) -> Frame:
        left_rgb, left_depth = self._render_view(width, height, focal_length, np.array([0.0, 0.0, z]))
        right_rgb, right_depth = self._render_view(width, height, focal_length, np.array([baseline, 0.0, z]))
        disparity = (focal_length * baseline / left_depth).astype(np.float32)
        visible = visible_in_right(left_depth, right_depth, disparity)
        rng = np.random.default_rng(seed)
        views = [self._quantise(view, noise, rng) for view in (left_rgb, right_rgb)]
        return Frame(name=f"z={z:g}m", left=views[0], right=views[1], ground_truth=disparity, nonoccluded=visible,
                     focal_length=focal_length, baseline=baseline)

    def boxes(self, *, width: int, height: int, focal_length: float, z: float = 0.0) -> list[tuple[float, float, float, float, float]]:
        """Where each bounded surface (the objects and poles, not the road, walls or sky) lies in
        the left view at ``z``: ``(x0, y0, x1, y1, depth m)`` per surface in front of the camera,
        its projected corners' box in pixels (unclipped, occlusion ignored) and its centre's depth."""
        cx, cy = (width - 1) / 2, (height - 1) / 2
        found = []
        for surface in self.surfaces:
            half_u, half_v = surface.extent
            if not (math.isfinite(half_u) and math.isfinite(half_v)):
                continue
            corners = np.array([surface.origin + su * half_u * surface.axis_u + sv * half_v * surface.axis_v
                                for su in (-1, 1) for sv in (-1, 1)]) - np.array([0.0, 0.0, z])
            if (corners[:, 2] <= 0.3).any():
                continue
            columns = focal_length * corners[:, 0] / corners[:, 2] + cx
            rows = focal_length * corners[:, 1] / corners[:, 2] + cy
            found.append((float(columns.min()), float(rows.min()), float(columns.max()), float(rows.max()),
                          float(surface.origin[2] - z)))
        return found

    @staticmethod
    def _quantise(view: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
        if noise > 0:
            view = view + rng.normal(0.0, noise, view.shape).astype(np.float32)
        return np.clip(np.rint(view), 0, 255).astype(np.uint8)

    def _render_view(self, width: int, height: int, focal_length: float, centre: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        cx, cy = (width - 1) / 2, (height - 1) / 2
        u, v = np.meshgrid((np.arange(width) - cx) / focal_length, (np.arange(height) - cy) / focal_length)
        rays = np.stack([u, v, np.ones_like(u)], axis=-1).astype(np.float64)
        depth = np.full((height, width), np.inf)
        colour = np.zeros((height, width, 3), np.float32)
        for surface in self.surfaces:
            normal = np.cross(surface.axis_u, surface.axis_v)
            facing = rays @ normal
            with np.errstate(divide="ignore", invalid="ignore"):
                distance = ((surface.origin - centre) @ normal) / facing  # = z, since ray z is 1
            points = centre + distance[..., None] * rays - surface.origin
            plane_u, plane_v = points @ surface.axis_u, points @ surface.axis_v
            hit = np.isfinite(distance) & (distance > 0.3) & (distance < depth) & _inside(surface, plane_u, plane_v)
            if not hit.any():
                continue
            # Pixel footprint on the surface, in texels, picks the mip-map level.
            slant = np.abs(facing) / np.linalg.norm(rays, axis=-1)
            footprint = distance * np.linalg.norm(rays, axis=-1) / focal_length / np.maximum(slant, 0.05)
            texels = _sample(surface, plane_u, plane_v, footprint / surface.texel_m, hit)
            depth[hit] = distance[hit]
            colour[hit] = texels
        return colour, depth.astype(np.float32)


def visible_in_right(left_depth: np.ndarray, right_depth: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """Which left pixels the right view sees: the right view's nearest surface at ``x - d`` is the
    same point (the same depth, to 2 %). Depths ``(H, W)`` along the optical axis, disparity in px."""
    height, width = disparity.shape
    columns = np.arange(width, dtype=np.float32)[None, :] - disparity
    rows = np.repeat(np.arange(height, dtype=np.float32)[:, None], width, axis=1)
    seen_depth = cv2.remap(right_depth, columns, rows, cv2.INTER_NEAREST, borderValue=0.0)
    return (columns >= 0) & (np.abs(seen_depth - left_depth) <= 0.02 * left_depth)


def _inside(surface: Surface, plane_u: np.ndarray, plane_v: np.ndarray) -> np.ndarray:
    half_u, half_v = surface.extent
    if surface.shape == "rectangle":
        return (np.abs(plane_u) <= half_u) & (np.abs(plane_v) <= half_v)
    if surface.shape == "ellipse":
        return (plane_u / half_u) ** 2 + (plane_v / half_v) ** 2 <= 1.0
    if surface.shape == "polygon":
        inside = np.ones(plane_u.shape, bool)
        corners = surface.polygon
        if corners is None:
            raise ValueError("a polygon surface needs its corners (polygon)")
        for start, end in zip(corners, np.roll(corners, -1, axis=0)):
            edge = end - start
            inside &= edge[0] * (plane_v - start[1]) - edge[1] * (plane_u - start[0]) >= 0
        return inside
    raise ValueError(f"unknown shape {surface.shape!r}")


@functools.cache
def _mip_map(path: Path) -> tuple[np.ndarray, ...]:
    """The mip-map pyramid of the photograph at ``path``, float32 RGB, finest first."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"texture {path} is missing or not an image")
    levels: list[np.ndarray] = [cv2.cvtColor(image, cv2.COLOR_BGR2RGB).astype(np.float32)]
    for _ in range(MIP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


def _sample(surface: Surface, plane_u: np.ndarray, plane_v: np.ndarray, footprint: np.ndarray,
            hit: np.ndarray) -> np.ndarray:
    """Colours of the hit pixels: the texture (tiled) at the hit points, at the footprint's mip level."""
    colours = sample_texture(surface.texture, plane_u[hit] / surface.texel_m, plane_v[hit] / surface.texel_m,
                             footprint[hit])
    colours *= np.asarray(surface.tint, np.float32)
    if surface.lanes:
        colours[_lane_markings(plane_u[hit], plane_v[hit])] = 235.0
    return colours


def sample_texture(name: str, tex_u: np.ndarray, tex_v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """RGB float32 ``(N, 3)`` in [0, 255] of the photograph ``name`` (a scikit-image file or a
    texture library's, :func:`~hsm_ros.datasets.textures.texture_path`), tiled, at texel
    coordinates ``tex_u``, ``tex_v`` ``(N,)``, each from the mip-map level that matches its pixel's
    ``footprint`` (texels per pixel)."""
    levels = _mip_map(texture_path(name))
    level = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-6))), 0, MIP_LEVELS - 1).astype(int)
    tex_u, tex_v = tex_u.astype(np.float32), tex_v.astype(np.float32)
    colours = np.empty((tex_u.size, 3), np.float32)
    for index in np.unique(level):
        chosen = level == index
        scale = 2.0 ** -index
        image = levels[index]
        # Tile by wrapping the coordinates; remap wants a 2D map no wider than 32767.
        map_x = _as_map(np.mod(tex_u[chosen] * scale, image.shape[1] - 1))
        map_y = _as_map(np.mod(tex_v[chosen] * scale, image.shape[0] - 1))
        sampled = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        colours[chosen] = sampled.reshape(-1, 3)[: int(chosen.sum())]
    return colours


def _as_map(values: np.ndarray, columns: int = 4096) -> np.ndarray:
    padded = np.zeros(-(-values.size // columns) * columns, np.float32)
    padded[: values.size] = values
    return padded.reshape(-1, columns)


def _lane_markings(across: np.ndarray, along: np.ndarray) -> np.ndarray:
    """Dashed lane lines at +-1.75 m and solid edge lines at +-5.25 m, 15 cm wide."""
    dashed = (np.abs(np.abs(across) - 1.75) < 0.075) & (np.mod(along, 9.0) < 3.0)
    solid = np.abs(np.abs(across) - 5.25) < 0.075
    return dashed | solid


def _unit(x: float, y: float, z: float) -> np.ndarray:
    vector = np.array([x, y, z], dtype=np.float64)
    return vector / np.linalg.norm(vector)


def driving_scene(*, rng: np.random.Generator, nearest_m: float, length_m: float = 120.0,
                  num_objects: int = 18, num_poles: int = 8) -> Scene:
    """A road between verges and house walls, a far sky, objects from ``nearest_m`` on."""
    ground = CAMERA_HEIGHT_M
    flat: dict[str, Any] = dict(axis_u=_unit(1, 0, 0), axis_v=_unit(0, 0, 1))
    surfaces = [
        Surface(origin=np.array([0.0, 0.0, SKY_DEPTH_M]), axis_u=_unit(1, 0, 0), axis_v=_unit(0, 1, 0),
                texture="hubble_deep_field.jpg", texel_m=12.0, tint=(0.35, 0.55, 1.3)),
        Surface(origin=np.array([0.0, ground, 0.0]), texture=ROAD_TEXTURE, texel_m=0.01,
                extent=(6.0, math.inf), lanes=True, tint=(0.8, 0.8, 0.85), **flat),
    ]
    for side in (-1, 1):  # kerbs and kerb-high verges either side of the 12 m road
        surfaces.append(Surface(origin=np.array([side * 33.0, ground - 0.12, 0.0]), texture=VERGE_TEXTURE,
                                texel_m=0.01, extent=(27.0, math.inf), **flat))
        surfaces.append(Surface(origin=np.array([side * 6.0, ground - 0.06, 0.0]), axis_u=_unit(0, 0, 1),
                                axis_v=_unit(0, 1, 0), texture=ROAD_TEXTURE, texel_m=0.005, shape="rectangle",
                                extent=(math.inf, 0.06), tint=(1.1, 1.1, 1.1)))
    for side in (-1, 1):
        wall_x = side * rng.uniform(9.0, 14.0)
        surfaces.append(Surface(origin=np.array([wall_x, ground - 4.0, 0.0]), axis_u=_unit(0, 0, 1),
                                axis_v=_unit(0, 1, 0), texture=WALL_TEXTURE, texel_m=0.012,
                                shape="rectangle", extent=(math.inf, 4.0),
                                tint=tuple(rng.uniform(0.6, 1.2, 3))))
    for _ in range(num_objects):
        z = nearest_m + (length_m - nearest_m) * rng.uniform() ** 1.5
        half_w, half_h = rng.uniform(0.3, 2.2), rng.uniform(0.4, 1.8)
        yaw = rng.uniform(-0.6, 0.6)  # slanted about the vertical axis
        axis_u = _unit(math.cos(yaw), 0, math.sin(yaw))
        shape = rng.choice(["rectangle", "ellipse", "polygon"])
        polygon = None
        if shape == "polygon":
            angles = np.sort(rng.uniform(0, 2 * math.pi, rng.integers(3, 7)))
            polygon = np.stack([half_w * np.cos(angles), half_h * np.sin(angles)], axis=1)
        lift = rng.uniform(0.0, 0.8) if shape != "rectangle" else 0.0
        surfaces.append(Surface(origin=np.array([rng.uniform(-7.0, 7.0), ground - half_h - lift, z]),
                                axis_u=axis_u, axis_v=_unit(0, 1, 0),
                                texture=str(rng.choice(object_textures())), texel_m=rng.uniform(0.003, 0.01),
                                shape=str(shape), extent=(half_w, half_h), polygon=polygon,
                                tint=tuple(rng.uniform(0.7, 1.2, 3))))
    for _ in range(num_poles):
        z = nearest_m + (length_m - nearest_m) * rng.uniform()
        half_h = rng.uniform(1.5, 3.0)
        surfaces.append(Surface(origin=np.array([rng.choice([-1, 1]) * rng.uniform(6.5, 8.5), ground - half_h, z]),
                                axis_u=_unit(1, 0, 0), axis_v=_unit(0, 1, 0), texture="camera.png",
                                texel_m=0.004, shape="rectangle", extent=(rng.uniform(0.04, 0.12), half_h),
                                tint=(0.6, 0.6, 0.6)))
    return Scene(surfaces)


def layered_scene(*, rng: np.random.Generator, focal_length: float, baseline: float, max_disparity: float,
                  num_shapes: tuple[int, int] = (4, 10), num_poles: tuple[int, int] = (1, 4)) -> Scene:
    """A generic training scene: a slanted, textured background plane and slanted shapes (ellipses,
    convex polygons, rectangles) and thin poles in front of it; disparities spread over
    ``[1, 0.95 max_disparity]`` (the paper's HR-VS role, without a driving layout)."""

    def depth_for(disparity: float) -> float:
        return focal_length * baseline / disparity

    def slanted_axes(limit: float) -> tuple[np.ndarray, np.ndarray]:
        yaw, pitch = rng.uniform(-limit, limit, 2)
        return _unit(math.cos(yaw), 0, math.sin(yaw)), _unit(0, math.cos(pitch), math.sin(pitch))

    background_disparity = rng.uniform(1.0, 0.4 * max_disparity)
    axis_u, axis_v = slanted_axes(0.7)
    background_depth = depth_for(background_disparity)
    surfaces = [Surface(origin=np.array([0.0, 0.0, background_depth]), axis_u=axis_u, axis_v=axis_v,
                        texture=str(rng.choice(object_textures(with_surfaces=True))),
                        texel_m=background_depth / focal_length * rng.uniform(0.3, 1.5),
                        tint=tuple(rng.uniform(0.7, 1.2, 3)))]
    # Disparity sampling denser near the background: most pixels are far, a few very close.
    for _ in range(rng.integers(*num_shapes, endpoint=True)):
        disparity = background_disparity + (0.95 * max_disparity - background_disparity) * rng.uniform() ** 1.5
        depth = depth_for(disparity)
        # Place the shape inside the view: x, y up to ~40 % of the field of view at that depth.
        half_view = depth * 0.5 / 0.8
        half_w, half_h = half_view * rng.uniform(0.08, 0.5, 2)
        shape = str(rng.choice(["rectangle", "ellipse", "polygon"]))
        polygon = None
        if shape == "polygon":
            angles = np.sort(rng.uniform(0, 2 * math.pi, rng.integers(3, 8)))
            polygon = np.stack([half_w * np.cos(angles), half_h * np.sin(angles)], axis=1)
        axis_u, axis_v = slanted_axes(0.8)
        surfaces.append(Surface(origin=np.array([rng.uniform(-0.8, 0.8) * half_view, rng.uniform(-0.6, 0.6) * half_view,
                                                 depth]),
                                axis_u=axis_u, axis_v=axis_v, texture=str(rng.choice(object_textures())),
                                texel_m=depth / focal_length * rng.uniform(0.3, 1.5), shape=shape,
                                extent=(half_w, half_h), polygon=polygon, tint=tuple(rng.uniform(0.6, 1.3, 3))))
    for _ in range(rng.integers(*num_poles, endpoint=True)):
        depth = depth_for(rng.uniform(background_disparity, 0.95 * max_disparity))
        half_view = depth * 0.5 / 0.8
        surfaces.append(Surface(origin=np.array([rng.uniform(-0.9, 0.9) * half_view, 0.0, depth]),
                                axis_u=_unit(1, 0, 0), axis_v=_unit(0, 1, 0),
                                texture=str(rng.choice(object_textures())),
                                texel_m=depth / focal_length * 0.5, shape="rectangle",
                                extent=(half_view * rng.uniform(0.005, 0.03), half_view * rng.uniform(0.5, 1.2)),
                                tint=tuple(rng.uniform(0.6, 1.3, 3))))
    return Scene(surfaces)


def stereo_rig(*, width: int, height: int, max_disparity: float, focal_length: float | None = None,
               baseline: float | None = None) -> tuple[float, float, float]:
    """``(focal_length, baseline, nearest object depth)`` so that no disparity exceeds ~95 % of
    ``max_disparity``: the road at the bottom row and the nearest objects both stay inside.

    ``focal_length`` (px, default 0.8 ``width``) and ``baseline`` (m, default the longest up to
    0.54 m that keeps the road inside) set a rig of one's own; a baseline that puts the road at
    the bottom row beyond 95 % of ``max_disparity`` is refused.
    """
    if width < 16 or height < 16 or max_disparity < 4:
        raise ValueError(f"need at least 16x16 pixels and max_disparity >= 4, got {width}x{height}, {max_disparity}")
    if not (focal_length is None or focal_length > 0) or not (baseline is None or baseline > 0):
        raise ValueError(f"focal_length and baseline must be positive, got {focal_length}, {baseline}")
    focal_length = 0.8 * width if focal_length is None else focal_length
    reach = 0.95 * max_disparity
    road_reach = reach * CAMERA_HEIGHT_M / (height / 2)  # the baseline that puts the road's bottom row at reach
    if baseline is None:
        baseline = min(0.54, road_reach)
    elif baseline > road_reach:
        raise ValueError(f"baseline {baseline:g} m puts the road at the bottom row at "
                         f"{baseline * (height / 2) / CAMERA_HEIGHT_M:.0f} px, beyond 95 % of max_disparity "
                         f"{max_disparity:g}; raise max_disparity or shorten the baseline (at most {road_reach:.3g} m)")
    nearest_m = focal_length * baseline / reach
    return focal_length, baseline, nearest_m


#: The far depth bin (m) the reports and the region benchmark score, and what counts as a far
#: vehicle's box there: at least ``MIN_VEHICLE_WIDTH`` px wide and at most ``MAX_VEHICLE_ASPECT``
#: times as tall (the scene's poles are not vehicles), ``BOX_PAD`` px around its projection (a
#: tracker's box is not tight), and sent only where ``MIN_VISIBLE`` of the box shows far pixels
#: (a tracker does not report what a nearer object hides).
FAR_M = (60.0, 115.0)
MIN_VEHICLE_WIDTH = 12
MAX_VEHICLE_ASPECT = 3.0
BOX_PAD = 2
MIN_VISIBLE = 0.3


def far_pixels(frame: Frame) -> np.ndarray:
    """Whether each pixel's ground truth lies in :data:`FAR_M` (needs the frame's rig)."""
    if frame.focal_length is None or frame.baseline is None:
        raise ValueError(f"{frame.name}: the far bin needs the frame's focal length and baseline")
    with np.errstate(divide="ignore"):
        depth = frame.focal_length * frame.baseline / frame.ground_truth
    return np.isfinite(frame.ground_truth) & (depth >= FAR_M[0]) & (depth < FAR_M[1])


def far_vehicle_boxes(scene: Scene, frame: Frame, *, z: float = 0.0) -> list[tuple[int, int, int, int]]:
    """``(x, y, width, height)`` of each far vehicle of ``scene`` that ``frame`` (its render at
    ``z``) shows, as a tracker would send it (see :data:`FAR_M`)."""
    height, width = frame.ground_truth.shape
    assert frame.focal_length is not None
    far = far_pixels(frame)
    boxes = []
    for x0, y0, x1, y1, depth_m in scene.boxes(width=width, height=height, focal_length=frame.focal_length, z=z):
        if not FAR_M[0] <= depth_m < FAR_M[1]:
            continue
        left, top = max(0, math.floor(x0) - BOX_PAD), max(0, math.floor(y0) - BOX_PAD)
        right, bottom = min(width, math.ceil(x1) + BOX_PAD), min(height, math.ceil(y1) + BOX_PAD)
        if right - left < MIN_VEHICLE_WIDTH or bottom - top > MAX_VEHICLE_ASPECT * (right - left):
            continue
        if far[top:bottom, left:right].mean() >= MIN_VISIBLE:
            boxes.append((left, top, right - left, bottom - top))
    return boxes


@dataclass(frozen=True)
class Drive:
    """One scene and the rig a camera drives through it with (:func:`drive`): ``focal_length``
    (px), ``baseline`` (m), forward at ``speed_m_s``, a frame every 1 / ``fps`` s."""

    scene: Scene
    focal_length: float
    baseline: float
    speed_m_s: float
    fps: float

    def z(self, index: int) -> float:
        """The camera's position along the road at frame ``index`` (m)."""
        return index * self.speed_m_s / self.fps


def driving_route(*, width: int, height: int, max_disparity: float, frames: int, fps: float = 10.0,
                  speed_m_s: float = 8.0, seed: int = 0, focal_length: float | None = None,
                  baseline: float | None = None) -> Drive:
    """The scene and rig of :func:`drive`'s frames: the rig :func:`stereo_rig`'s, the nearest
    object beyond where the camera ends up."""
    focal_length, baseline, nearest_m = stereo_rig(width=width, height=height, max_disparity=max_disparity,
                                                   focal_length=focal_length, baseline=baseline)
    travel_m = speed_m_s * frames / fps
    scene = driving_scene(rng=np.random.default_rng(seed), nearest_m=nearest_m + travel_m)
    return Drive(scene, focal_length, baseline, speed_m_s, fps)


def drive(*, width: int, height: int, max_disparity: float, frames: int, fps: float = 10.0,
          speed_m_s: float = 8.0, seed: int = 0, noise: float = 1.0, focal_length: float | None = None,
          baseline: float | None = None) -> Iterator[Frame]:
    """Frames of one scene with the camera driving forward at ``speed_m_s``; ``noise`` is the
    sensor noise's standard deviation (8-bit grey levels, each view its own); the rig is
    :func:`stereo_rig`'s, ``focal_length`` (px) and ``baseline`` (m) as it takes them
    (:func:`driving_route` gives the scene and rig)."""
    route = driving_route(width=width, height=height, max_disparity=max_disparity, frames=frames, fps=fps,
                          speed_m_s=speed_m_s, seed=seed, focal_length=focal_length, baseline=baseline)
    for index in range(frames):
        yield route.scene.render(width=width, height=height, focal_length=route.focal_length, baseline=route.baseline,
                                 z=route.z(index), noise=noise, seed=seed * 100_003 + index)


def textured_pair(height: int, width: int, *, shift: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth random RGB texture (left) and its view shifted by ``shift`` pixels (right).

    The ground truth is a constant disparity of ``shift`` everywhere except the ``shift``
    leftmost columns of the left image, which the right view does not see.
    """
    if height < 1 or width < 1 or shift < 0:
        raise ValueError(f"need height, width >= 1 and shift >= 0, got {height}, {width}, {shift}")
    rng = np.random.default_rng(seed)
    texture = cv2.GaussianBlur(rng.integers(0, 256, (height, width + shift, 3), dtype=np.uint8), (5, 5), 0)
    return np.ascontiguousarray(texture[:, :width]), np.ascontiguousarray(texture[:, shift:])
