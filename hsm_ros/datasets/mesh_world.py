"""Synthetic rectified stereo from meshes, materials and lights, ray cast with Embree (no ROS, no model).

Where :mod:`hsm_ros.datasets.synthetic` composes flat, matte, evenly lit planes, a mesh world has what
real images have and those planes lack: solid shapes (boxes, cylinders, spheres, tori, cones,
extruded prisms, lumpy blobs, vehicles, poles, fences, foliage-like clutter) at many depths;
shading by a sun and fill lights with cast shadows; Lambertian and specular surfaces whose
highlights sit at different points in the two views; mirror-like surfaces that reflect the sky
(windows, glass); textureless, repetitive and dark materials; a sky with a sun. Camera effects
(noise, blur, vignetting, white balance, JPEG) come from the training augmentations
(:func:`hsm_ros.training.augment.sensor_effects`), which apply to every source alike; the
renderer adds a per-camera exposure.

Geometry is exact: disparity is ``f B / z`` of the first surface the left ray hits, and both
views shade the same 3D point with the same texture (sampled by position, triplanar), so on
Lambertian surfaces ``left(x, y) = right(x - d, y)`` wherever the point is visible in both.
Rays are cast by trimesh with Embree (``embreex``); deterministic given a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import trimesh

from .frame import Frame
from .synthetic import SKY_DEPTH_M, sample_texture
from .textures import ROAD_TEXTURE, VERGE_TEXTURE, WALL_TEXTURE, object_textures

#: Material patterns: a photograph, one flat colour (textureless), stripes and a checkerboard (repetitive).
PATTERNS = ("photo", "flat", "stripes", "checker")
CAMERA_HEIGHT_M = 1.6


@dataclass(frozen=True)
class Material:
    """How a surface looks: ``pattern`` (one of :data:`PATTERNS`; ``texture`` names the photograph
    for "photo"), ``texel_m`` (metres per texel, or the pattern's period), an albedo ``tint`` (RGB
    factors on a [0, 1] albedo), a Blinn-Phong ``specular`` weight and ``shininess`` (0 =
    Lambertian), and ``reflective``: the share of the sky mirrored (view-dependent, like glass)."""

    pattern: str = "photo"
    texture: str = "brick.png"
    texel_m: float = 0.01
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    specular: float = 0.0
    shininess: float = 50.0
    reflective: float = 0.0

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {', '.join(PATTERNS)}, got {self.pattern!r}")
        if self.texel_m <= 0 or self.specular < 0 or not 0 <= self.reflective <= 1:
            raise ValueError(f"need texel_m > 0, specular >= 0 and reflective in [0, 1], got {self.texel_m}, "
                             f"{self.specular}, {self.reflective}")

    @property
    def lambertian(self) -> bool:
        return self.specular == 0 and self.reflective == 0


@dataclass(frozen=True)
class Body:
    """A mesh (world coordinates, metres; camera frame: x right, y down, z forward) and its
    material; ``smooth`` interpolates vertex normals (spheres, cylinders' sides, blobs)."""

    mesh: trimesh.Trimesh
    material: Material
    smooth: bool = False


@dataclass(frozen=True)
class Sky:
    """Light and background: the unit ``sun`` direction (towards the sun; y is down, so up is
    -y), its RGB ``sun_colour``, directional ``fill`` lights (direction, colour) that cast no
    shadows, an ``ambient`` term, and the sky's ``zenith`` and ``horizon`` colours (RGB, [0, 1])."""

    sun: np.ndarray = field(default_factory=lambda: _unit(0.3, -1.0, 0.4))
    sun_colour: tuple[float, float, float] = (1.0, 0.97, 0.9)
    fill: tuple[tuple[np.ndarray, tuple[float, float, float]], ...] = ()
    ambient: tuple[float, float, float] = (0.25, 0.27, 0.3)
    zenith: tuple[float, float, float] = (0.25, 0.45, 0.85)
    horizon: tuple[float, float, float] = (0.75, 0.82, 0.9)

    def radiance(self, directions: np.ndarray) -> np.ndarray:
        """RGB ``(N, 3)`` seen along unit ``directions`` ``(N, 3)``: a gradient from horizon to
        zenith and a sun disk with a glow."""
        elevation = np.clip(-directions[:, 1], 0.0, 1.0)[:, None] ** 0.5
        colour = (1 - elevation) * np.asarray(self.horizon) + elevation * np.asarray(self.zenith)
        towards_sun = np.clip(directions @ self.sun, 0.0, 1.0)[:, None]
        return colour + np.asarray(self.sun_colour) * (6.0 * (towards_sun > 0.9995) + 0.4 * towards_sun ** 64)


@dataclass
class MeshScene:
    """Bodies under a sky; :meth:`render` gives the rectified pair with the left camera at ``z``."""

    bodies: list[Body]
    sky: Sky = field(default_factory=Sky)

    def __post_init__(self) -> None:
        if not self.bodies:
            raise ValueError("a mesh scene needs at least one body")
        self._mesh = _concatenate([body.mesh for body in self.bodies])
        self._body_of_face = np.repeat(np.arange(len(self.bodies)), [len(body.mesh.faces) for body in self.bodies])
        if not trimesh.ray.has_embree:
            raise RuntimeError("the mesh world casts rays with Embree: pip install embreex (wheels for x86_64)")
        self._rays = trimesh.ray.ray_pyembree.RayMeshIntersector(self._mesh)

    def render(self, *, width: int, height: int, focal_length: float, baseline: float, z: float = 0.0,
               exposure: tuple[float, float] = (1.0, 1.0), lambertian: bool = False) -> Frame:
        """The pair (uint8 RGB ``(height, width, 3)``), disparity ``f B / z`` (float32 px; NaN =
        unknown in the sky) and the mask of left pixels the right view sees (False in the sky).
        ``exposure``: each camera's gain; ``lambertian`` renders every material without specular
        and mirror terms (a pair that warps exactly, for checking the ground truth)."""
        if width < 16 or height < 16 or focal_length <= 0 or baseline <= 0:
            raise ValueError(f"need at least 16x16 pixels and positive focal length and baseline, got "
                             f"{width}x{height}, {focal_length}, {baseline}")
        left, depth = self._render_view(width, height, focal_length, np.array([0.0, 0.0, z]), exposure[0], lambertian)
        right, _ = self._render_view(width, height, focal_length, np.array([baseline, 0.0, z]), exposure[1],
                                     lambertian)
        disparity = (focal_length * baseline / depth).astype(np.float32)
        # The sky has no ground truth (NaN), as in real datasets: supervised at ~0 px, its smooth
        # gradient would teach "textureless means far", which costs real-image accuracy.
        disparity[depth >= SKY_DEPTH_M] = np.nan
        return Frame(name=f"mesh z={z:g}m", left=left, right=right, ground_truth=disparity,
                     nonoccluded=self._seen_from(np.array([baseline, 0.0, z]), depth, focal_length, disparity),
                     focal_length=focal_length, baseline=baseline)

    def _seen_from(self, centre: np.ndarray, depth: np.ndarray, focal_length: float, disparity: np.ndarray
                   ) -> np.ndarray:
        """Which left pixels (``depth`` along the axis, metres) the camera at ``centre`` sees: inside
        its image (``x - d >= 0``) and nothing hit on the ray from it before the pixel's point (a
        ray cast per pixel, exact at edges and through foliage, unlike comparing depth maps)."""
        height, width = depth.shape
        rows, columns = np.mgrid[:height, :width]
        points = np.stack([(columns - (width - 1) / 2) / focal_length * depth,
                           (rows - (height - 1) / 2) / focal_length * depth, depth], axis=-1).reshape(-1, 3)
        points[:, 2] += centre[2]
        reach, _ = self.first_hits(np.broadcast_to(centre, points.shape).copy(), points - centre)
        # The point itself is at 1; a hit within 0.1 % of the way before it is that surface.
        return ((columns - disparity) >= 0) & (reach > 0.999).reshape(height, width)

    def first_hits(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per ray: the distance along ``directions`` to the first surface (inf where none) and
        the face hit (-1 where none)."""
        locations, rays, faces = self._rays.intersects_location(origins, directions, multiple_hits=False)
        distance = np.full(len(origins), np.inf)
        face = np.full(len(origins), -1, np.int64)
        scale = np.linalg.norm(directions[rays], axis=1)
        distance[rays] = np.linalg.norm(locations - origins[rays], axis=1) / scale
        face[rays] = faces
        return distance, face

    def _render_view(self, width: int, height: int, focal_length: float, centre: np.ndarray, gain: float,
                     lambertian: bool) -> tuple[np.ndarray, np.ndarray]:
        cx, cy = (width - 1) / 2, (height - 1) / 2
        u, v = np.meshgrid((np.arange(width) - cx) / focal_length, (np.arange(height) - cy) / focal_length)
        rays = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)  # z = 1: distance along it is depth
        depth, face = self.first_hits(np.broadcast_to(centre, rays.shape).copy(), rays)
        hit = face >= 0
        unit_rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
        colour = np.empty((len(rays), 3))
        colour[~hit] = self.sky.radiance(unit_rays[~hit])
        if hit.any():
            points = centre + depth[hit, None] * rays[hit]
            footprint = depth[hit] * np.linalg.norm(rays[hit], axis=1) / focal_length
            colour[hit] = self._shade(points, face[hit], unit_rays[hit], footprint, lambertian)
        depth[~hit] = SKY_DEPTH_M
        image = np.clip(np.rint(255.0 * gain * colour), 0, 255).astype(np.uint8).reshape(height, width, 3)
        return image, depth.reshape(height, width).astype(np.float32)

    def _shade(self, points: np.ndarray, faces: np.ndarray, view: np.ndarray, footprint: np.ndarray,
               lambertian: bool) -> np.ndarray:
        """RGB radiance of surface ``points`` on ``faces`` seen along unit ``view`` rays."""
        normals = self._normals(points, faces)
        normals[np.einsum("ij,ij->i", normals, view) > 0] *= -1  # facing the camera (thin sheets)
        slant = np.maximum(-np.einsum("ij,ij->i", normals, view), 0.05)
        bodies = self._body_of_face[faces]
        albedo = np.empty_like(points)
        specular, shininess, reflective = (np.zeros(len(points)) for _ in range(3))
        for index in np.unique(bodies):
            chosen = bodies == index
            material = self.bodies[index].material
            albedo[chosen] = _albedo(material, points[chosen], normals[chosen], footprint[chosen] / slant[chosen])
            if not lambertian:
                specular[chosen], shininess[chosen] = material.specular, material.shininess
                reflective[chosen] = material.reflective
        # Shadow rays start a little off the surface (by ~1 mm per 10 m of depth).
        offset = points + normals * (1e-4 * np.linalg.norm(points, axis=1, keepdims=True) + 1e-4)
        lit = ~self._rays.intersects_any(offset, np.broadcast_to(self.sky.sun, points.shape).copy())
        light = np.asarray(self.sky.ambient) + lit[:, None] * np.clip(normals @ self.sky.sun, 0, None)[:, None] \
            * np.asarray(self.sky.sun_colour)
        for direction, fill_colour in self.sky.fill:
            light = light + np.clip(normals @ direction, 0, None)[:, None] * np.asarray(fill_colour)
        radiance = albedo * light
        if specular.any():
            halfway = self.sky.sun - view
            halfway /= np.linalg.norm(halfway, axis=1, keepdims=True)
            highlight = np.clip(np.einsum("ij,ij->i", normals, halfway), 0, 1) ** shininess
            radiance += (lit * specular * highlight)[:, None] * np.asarray(self.sky.sun_colour)
        if reflective.any():
            mirrored = view - 2 * np.einsum("ij,ij->i", view, normals)[:, None] * normals
            radiance = (1 - reflective[:, None]) * radiance + reflective[:, None] * self.sky.radiance(mirrored)
        return radiance

    def _normals(self, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        normals = self._mesh.face_normals[faces].copy()
        smooth = np.array([body.smooth for body in self.bodies])[self._body_of_face[faces]]
        if smooth.any():
            corners = self._mesh.faces[faces[smooth]]
            weights = trimesh.triangles.points_to_barycentric(self._mesh.vertices[corners], points[smooth])
            blended = np.einsum("ij,ijk->ik", weights, self._mesh.vertex_normals[corners])
            normals[smooth] = blended / np.maximum(np.linalg.norm(blended, axis=1, keepdims=True), 1e-9)
        return normals


def _albedo(material: Material, points: np.ndarray, normals: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
    """Albedo RGB ``(N, 3)`` in [0, 1] at ``points``: the pattern projected along the normal's
    dominant axis (triplanar), so both views see the same value at the same point."""
    axis = np.argmax(np.abs(normals), axis=1)
    first = np.where(axis == 0, points[:, 2], points[:, 0])
    second = np.where(axis == 1, points[:, 2], points[:, 1])
    tint = np.asarray(material.tint)
    if material.pattern == "photo":
        texels = sample_texture(material.texture, first / material.texel_m, second / material.texel_m,
                                footprint_m / material.texel_m)
        return texels / 255.0 * tint
    if material.pattern == "flat":
        return np.broadcast_to(0.6 * tint, points.shape).copy()
    # Stripes and checkers are filtered to the pixel's footprint (no aliasing where they are fine).
    sharpness = material.texel_m / (4 * np.maximum(footprint_m, 1e-9))
    wave = np.clip(np.sin(2 * math.pi * first / material.texel_m) * sharpness, -1, 1)
    if material.pattern == "checker":
        wave = wave * np.clip(np.sin(2 * math.pi * second / material.texel_m) * sharpness, -1, 1)
    return (0.45 + 0.35 * wave)[:, None] * tint


def _unit(x: float, y: float, z: float) -> np.ndarray:
    vector = np.array([x, y, z], dtype=np.float64)
    return vector / np.linalg.norm(vector)


def _placed(mesh: trimesh.Trimesh, rng: np.random.Generator, position: np.ndarray, *, spin: bool = True
            ) -> trimesh.Trimesh:
    """``mesh`` rotated at random (about every axis with ``spin``, else about the vertical) and
    moved to ``position``."""
    if spin:
        rotation = trimesh.transformations.random_rotation_matrix(rng.uniform(size=3))
    else:
        rotation = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * math.pi), [0, 1, 0])
    mesh.apply_transform(rotation)
    mesh.apply_translation(position)
    return mesh


def random_material(rng: np.random.Generator, *, scale_m: float) -> Material:
    """A material for a surface about ``scale_m`` across: mostly photographs (matte or shiny),
    and textureless, repetitive, dark and mirror-like ones."""
    kind = rng.choice(["matte", "shiny", "flat", "stripes", "checker", "dark", "glass"],
                      p=[0.42, 0.18, 0.1, 0.06, 0.06, 0.1, 0.08])
    texel_m = scale_m * float(np.exp(rng.uniform(np.log(0.002), np.log(0.02))))
    tint = tuple(rng.uniform(0.6, 1.25, 3))
    texture = str(rng.choice(object_textures(with_surfaces=True)))
    if kind == "matte":
        return Material(texture=texture, texel_m=texel_m, tint=tint)
    if kind == "shiny":
        return Material(texture=texture, texel_m=texel_m, tint=tint, specular=float(rng.uniform(0.3, 1.2)),
                        shininess=float(np.exp(rng.uniform(np.log(10), np.log(400)))))
    if kind == "flat":
        return Material(pattern="flat", tint=tint, specular=float(rng.choice([0.0, rng.uniform(0.2, 0.8)])))
    if kind in ("stripes", "checker"):
        return Material(pattern=str(kind), texel_m=scale_m * float(rng.uniform(0.05, 0.3)), tint=tint)
    if kind == "dark":
        return Material(texture=texture, texel_m=texel_m, tint=tuple(np.asarray(tint) * rng.uniform(0.05, 0.2)))
    return Material(pattern="flat", tint=tuple(np.asarray(tint) * 0.2), reflective=float(rng.uniform(0.5, 0.9)),
                    specular=1.0, shininess=300.0)


def random_shape(rng: np.random.Generator, size_m: float) -> tuple[trimesh.Trimesh, bool]:
    """A random solid about ``size_m`` across, and whether its normals are smooth."""
    kind = rng.choice(["box", "cylinder", "sphere", "torus", "cone", "capsule", "prism", "blob", "pole", "fence",
                       "foliage"])
    half = size_m / 2
    if kind == "box":
        return trimesh.creation.box(extents=size_m * rng.uniform(0.2, 1.0, 3)), False
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=half * rng.uniform(0.2, 1.0), height=size_m * rng.uniform(0.3, 1.5),
                                         sections=48), True
    if kind == "sphere":
        return trimesh.creation.icosphere(subdivisions=3, radius=half), True
    if kind == "torus":
        major = half * rng.uniform(0.5, 0.9)
        return trimesh.creation.torus(major_radius=major, minor_radius=major * rng.uniform(0.1, 0.45),
                                      major_sections=48, minor_sections=24), True
    if kind == "cone":
        return trimesh.creation.cone(radius=half * rng.uniform(0.3, 1.0), height=size_m, sections=48), True
    if kind == "capsule":
        return trimesh.creation.capsule(height=size_m * rng.uniform(0.2, 0.8), radius=half * rng.uniform(0.2, 0.5),
                                        count=[24, 24]), True
    if kind == "prism":  # an extruded star-shaped polygon
        sides = int(rng.integers(3, 9))
        angles = np.sort(rng.uniform(0, 2 * math.pi, sides))
        radii = half * rng.uniform(0.4, 1.0, sides)
        outline = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
        vertices = np.vstack([[0.0, 0.0], outline])
        triangles = np.array([[0, 1 + i, 1 + (i + 1) % sides] for i in range(sides)])
        return trimesh.creation.extrude_triangulation(vertices, triangles, height=size_m * rng.uniform(0.05, 0.8)), \
            False
    if kind == "blob":
        blob = trimesh.creation.icosphere(subdivisions=3, radius=half)
        lumps = rng.normal(size=(4, 3))
        bump = np.sum([np.sin(blob.vertices @ lump / half * 2 + rng.uniform(0, 6)) for lump in lumps], axis=0)
        blob.vertices *= (1 + 0.12 * bump)[:, None]
        return trimesh.Trimesh(blob.vertices, blob.faces), True
    if kind == "pole":  # thin structures
        return trimesh.creation.cylinder(radius=size_m * rng.uniform(0.005, 0.03), height=size_m * 2.5,
                                         sections=12), True
    if kind == "fence":  # a lattice of thin bars
        bars = []
        count = int(rng.integers(3, 9))
        thickness = size_m * rng.uniform(0.01, 0.04)
        for index in range(count):
            offset = (index / (count - 1) - 0.5) * size_m
            bars.append(trimesh.creation.box(extents=[thickness, size_m, thickness]).apply_translation([offset, 0, 0]))
        for height in (-0.3, 0.3):
            bars.append(trimesh.creation.box(extents=[size_m, thickness, thickness])
                        .apply_translation([0, height * size_m, 0]))
        return _concatenate(bars), False
    # Foliage-like clutter: many small leaves (thin triangles) about a centre.
    leaves = int(rng.integers(60, 250))
    centres = rng.normal(0, half / 2, (leaves, 1, 3))
    corners = centres + rng.normal(0, size_m * 0.06, (leaves, 3, 3))
    return trimesh.Trimesh(corners.reshape(-1, 3), np.arange(leaves * 3).reshape(-1, 3)), False


def _concatenate(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    """``trimesh.util.concatenate`` of triangle meshes: one triangle mesh (trimesh annotates the
    result as any Geometry)."""
    merged = trimesh.util.concatenate(meshes)
    assert isinstance(merged, trimesh.Trimesh)
    return merged


def _flat_box(centre: tuple[float, float, float], extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents).apply_translation(centre)


def _random_sky(rng: np.random.Generator) -> Sky:
    elevation, azimuth = rng.uniform(0.15, 1.3), rng.uniform(-math.pi, math.pi)
    sun = np.array([math.cos(elevation) * math.sin(azimuth), -math.sin(elevation), math.cos(elevation) * math.cos(azimuth)])
    warmth = rng.uniform(-0.1, 0.15)
    strength = rng.uniform(0.5, 1.1)
    fill = tuple((_unit(*rng.normal(size=3)), tuple(rng.uniform(0.05, 0.3) * np.array([1.0, 1.0, 1.05])))
                 for _ in range(int(rng.integers(0, 3))))
    return Sky(sun=sun, sun_colour=tuple(strength * np.array([1 + warmth, 1.0, 1 - warmth])), fill=fill,
               ambient=tuple(rng.uniform(0.08, 0.35) * np.array([0.95, 1.0, 1.1])),
               zenith=tuple(rng.uniform(0.15, 0.5) * np.array([0.6, 0.8, 1.3])),
               horizon=tuple(rng.uniform(0.5, 0.95) * np.array([0.95, 0.97, 1.0])))


def floating_scene(*, rng: np.random.Generator, focal_length: float, baseline: float, max_disparity: float,
                   width: int, num_objects: tuple[int, int] = (8, 24)) -> MeshScene:
    """Scene Flow-style: random solids tumbling in front of a room or an open ground, largest
    disparity about ``0.95 max_disparity``, most pixels farther."""

    def depth_for(disparity: float) -> float:
        return focal_length * baseline / disparity

    half_fov = width / 2 / focal_length
    background_disparity = rng.uniform(1.0, max(1.0, 0.4 * max_disparity))
    background = depth_for(background_disparity)
    span = background * half_fov * 4
    room = rng.uniform() < 0.5
    bodies = [Body(_flat_box((0, 0, background + 0.05 * span), (span, span, 0.1 * span)),
                   random_material(rng, scale_m=span))] if room else []
    floor_y = rng.uniform(0.3, 1.0) * background * half_fov
    bodies.append(Body(_flat_box((0, floor_y + 0.05 * span, background / 2), (span, 0.1 * span, background * 1.2)),
                       random_material(rng, scale_m=span / 4)))
    for _ in range(int(rng.integers(*num_objects, endpoint=True))):
        # Denser near the background: most pixels are far, a few very close.
        depth = depth_for(background_disparity + (0.95 * max_disparity - background_disparity)
                          * rng.uniform() ** 1.5)
        half_view = depth * half_fov
        size = half_view * rng.uniform(0.1, 0.8)
        mesh, smooth = random_shape(rng, size)
        # The centre one size behind ``depth``: no part of the solid comes nearer than ``depth``.
        position = np.array([rng.uniform(-1, 1) * half_view, rng.uniform(-0.7, 0.7) * half_view, depth + size])
        bodies.append(Body(_placed(mesh, rng, position), random_material(rng, scale_m=size), smooth))
    return MeshScene(bodies, _random_sky(rng))


def _upright_cylinder(radius: float, height: float, foot: tuple[float, float, float]) -> trimesh.Trimesh:
    """A vertical cylinder (a pole, a trunk) standing on ``foot`` (x, ground y, z)."""
    cylinder = trimesh.creation.cylinder(radius=radius, height=height, sections=16)
    cylinder.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]))
    return cylinder.apply_translation([foot[0], foot[1] - height / 2, foot[2]])


def _vehicle(rng: np.random.Generator, x: float, z: float, ground: float) -> list[Body]:
    length, width_m, height = rng.uniform(3.6, 5.0), rng.uniform(1.6, 2.0), rng.uniform(1.3, 1.8)
    paint = Material(pattern="flat", tint=tuple(rng.uniform(0.1, 1.4, 3)), specular=float(rng.uniform(0.3, 1.0)),
                     shininess=float(rng.uniform(40, 200)))
    glass = Material(pattern="flat", tint=(0.1, 0.1, 0.12), reflective=float(rng.uniform(0.5, 0.85)), specular=1.0,
                     shininess=300.0)
    tyre = Material(pattern="flat", tint=(0.08, 0.08, 0.08))
    wheel = 0.33
    body = _flat_box((x, ground - wheel - (height * 0.55) / 2, z), (width_m, height * 0.55, length))
    cabin = _flat_box((x, ground - wheel - height * 0.55 - (height * 0.4) / 2, z + 0.2),
                      (width_m * 0.9, height * 0.4, length * 0.55))
    wheels = []
    for side in (-1, 1):
        for end in (-1, 1):
            cylinder = trimesh.creation.cylinder(radius=wheel, height=0.25, sections=24)
            cylinder.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [0, 0, 1]))
            wheels.append(cylinder.apply_translation([x + side * (width_m / 2 - 0.1), ground - wheel,
                                                      z + end * length * 0.32]))
    return [Body(body, paint), Body(cabin, glass), Body(_concatenate(wheels), tyre, smooth=True)]


def driving_mesh_scene(*, rng: np.random.Generator, nearest_m: float, length_m: float = 120.0,
                       num_vehicles: int = 8, num_poles: int = 10, num_trees: int = 8) -> MeshScene:
    """A street: road, kerbs and pavements, building blocks with mirror-like windows, parked and
    oncoming vehicles, poles with signs, trees, a sky with a sun; objects from ``nearest_m`` on."""
    ground = CAMERA_HEIGHT_M
    road = Material(texture=ROAD_TEXTURE, texel_m=0.01, tint=tuple(rng.uniform(0.6, 0.9) * np.ones(3)))
    bodies = [Body(_flat_box((0, ground + 0.05, length_m / 2), (12.0, 0.1, length_m * 1.5)), road)]
    marking = Material(pattern="flat", tint=(1.5, 1.5, 1.45))
    dashes = [_flat_box((lane, ground - 0.002, z0 + 1.5), (0.15, 0.004, 3.0))
              for lane in (-1.75, 1.75) for z0 in np.arange(0, length_m, 9.0)]
    bodies.append(Body(_concatenate(dashes), marking))
    for side in (-1, 1):
        bodies.append(Body(_flat_box((side * 9.0, ground - 0.07, length_m / 2), (6.0, 0.24, length_m * 1.5)),
                           Material(texture=VERGE_TEXTURE if rng.uniform() < 0.4 else ROAD_TEXTURE, texel_m=0.008,
                                    tint=tuple(rng.uniform(0.7, 1.2, 3)))))
        z = rng.uniform(-5, 10)
        while z < length_m:
            depth_m, front = rng.uniform(6, 15), rng.uniform(8, 30)
            storey = rng.uniform(5, 20)
            x = side * (12.0 + depth_m / 2 + rng.uniform(0, 3))
            bodies.append(Body(_flat_box((x, ground - storey / 2, z + front / 2), (depth_m, storey, front)),
                               Material(texture=WALL_TEXTURE if rng.uniform() < 0.5
                                        else str(rng.choice(object_textures())),
                                        texel_m=float(rng.uniform(0.008, 0.02)), tint=tuple(rng.uniform(0.5, 1.2, 3)),
                                        specular=float(rng.choice([0.0, 0.3])))))
            windows = [_flat_box((x - side * (depth_m / 2 + 0.03), ground - level, z + along), (0.05, 1.2, 1.4))
                       for level in np.arange(2.5, storey - 1, 3.0) for along in np.arange(1.5, front - 1, 3.0)]
            if windows:
                bodies.append(Body(_concatenate(windows),
                                   Material(pattern="flat", tint=(0.15, 0.15, 0.18), reflective=0.7, specular=1.0,
                                            shininess=300.0)))
            z += front + rng.uniform(0, 6)
    for _ in range(num_vehicles):
        z = nearest_m + 2.5 + (length_m - nearest_m) * rng.uniform() ** 1.5
        bodies += _vehicle(rng, float(rng.choice([-4.5, -1.75, 1.75, 4.5])) + rng.uniform(-0.3, 0.3), z, ground)
    for _ in range(num_poles):
        z, x = nearest_m + (length_m - nearest_m) * rng.uniform(), rng.choice([-1, 1]) * rng.uniform(6.3, 7.5)
        height = rng.uniform(2.5, 7.0)
        bodies.append(Body(_upright_cylinder(rng.uniform(0.03, 0.1), height, (x, ground, z)),
                           Material(pattern="flat", tint=tuple(rng.uniform(0.3, 0.9) * np.ones(3)), specular=0.5,
                                    shininess=60.0), smooth=True))
        if rng.uniform() < 0.5:
            sign = trimesh.creation.cylinder(radius=0.35, height=0.03, sections=32)
            sign.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, [1, 0, 0]) @
                                 trimesh.transformations.rotation_matrix(math.pi / 2, [0, 1, 0]))
            bodies.append(Body(sign.apply_translation([x, ground - height + 0.4, z - 0.12]),
                               Material(texture=str(rng.choice(object_textures())), texel_m=0.003)))
    for _ in range(num_trees):
        z, x = nearest_m + (length_m - nearest_m) * rng.uniform(), rng.choice([-1, 1]) * rng.uniform(7.0, 11.0)
        height = rng.uniform(3.0, 8.0)
        bodies.append(Body(_upright_cylinder(rng.uniform(0.1, 0.3), height, (x, ground, z)),
                           Material(texture="brick.png", texel_m=0.01, tint=(0.45, 0.32, 0.22)), smooth=True))
        crown, _ = random_shape(np.random.default_rng(rng.integers(1 << 30)), height * 0.6)
        leaves = Material(texture="grass.png", texel_m=0.004, tint=tuple(rng.uniform(0.4, 0.9) * np.array([0.6, 1.0, 0.5])))
        bodies.append(Body(_placed(crown, rng, np.array([x, ground - height, z])), leaves))
    return MeshScene(bodies, _random_sky(rng))


def render_mesh_pair(rng: np.random.Generator, *, width: int, height: int, max_disparity: float,
                     driving_share: float = 0.3, baseline: float = 0.5) -> Frame:
    """One random mesh-world pair whose largest disparity is about ``max_disparity``: a street
    (``driving_share`` of draws; the rig's baseline set to reach it) or floating solids, each
    camera at its own exposure (0.85-1.15)."""
    focal_length = 0.8 * width
    exposure = (float(rng.uniform(0.85, 1.15)), float(rng.uniform(0.85, 1.15)))
    if rng.uniform() < driving_share:
        # The road at the bottom row sets the largest disparity: d = f B (height / 2) / (f h).
        street_baseline = 0.95 * max_disparity * CAMERA_HEIGHT_M / (height / 2)
        nearest_m = focal_length * street_baseline / (0.95 * max_disparity)
        scene = driving_mesh_scene(rng=rng, nearest_m=nearest_m)
        return scene.render(width=width, height=height, focal_length=focal_length, baseline=street_baseline,
                            exposure=exposure)
    scene = floating_scene(rng=rng, focal_length=focal_length, baseline=baseline, max_disparity=max_disparity,
                           width=width)
    return replace(scene.render(width=width, height=height, focal_length=focal_length, baseline=baseline,
                                exposure=exposure), name="mesh floating")
