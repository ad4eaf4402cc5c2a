"""CPU rendering with pybullet's ER_TINY_RENDERER: object crops and multi-object scenes.

Why a *fixed* camera distance: the model must see size (a 4 cm cube and a 20 cm cube of
the same material differ in graspable/liftable), so crops are taken from a robot camera
at a constant distance rather than zoomed to fit. Pose, lighting and background colour
are random — drawn only from the render stream handed in, so the same seed gives the
same image bytes in any process.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .catalogue import ObjectSpec, create_body, place_on_ground


@dataclass(frozen=True)
class CameraConfig:
    crop_size: int = 224
    crop_fov_deg: float = 50.0
    crop_distance_m: float = 0.55  # fixed, so apparent size tells real size
    crop_elevation_deg: tuple[float, float] = (25.0, 60.0)
    scene_width: int = 640
    scene_height: int = 480
    scene_fov_deg: float = 60.0
    scene_distance_m: float = 1.7
    scene_elevation_deg: tuple[float, float] = (35.0, 55.0)
    scene_extent_m: tuple[float, float] = (1.3, 0.9)  # x, y region objects are placed in
    near_m: float = 0.02
    far_m: float = 30.0
    shadow_probability: float = 0.5


@dataclass
class SceneImage:
    rgb: np.ndarray  # H × W × 3 uint8
    boxes: list[list[int]]  # [x0, y0, x1, y1] pixel edges (x1, y1 exclusive), one per *visible* object
    slots: list[int]  # index into the scene's spec list for each box


@contextlib.contextmanager
def _render_client() -> Iterator:
    from .labels import PhysicsClient

    pb = PhysicsClient()
    try:
        ground = pb.createMultiBody(0, -1, pb.createVisualShape(pb.GEOM_BOX, halfExtents=[15, 15, 0.01]),
                                    [0, 0, -0.01])
        yield pb, ground
    finally:
        pb.close()


def _random_light(rng: np.random.Generator, config: CameraConfig) -> dict:
    az, el = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(30), math.radians(80))
    tint = rng.uniform(0.85, 1.0, 3)
    return dict(lightDirection=[math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)],
                lightColor=tint.tolist(), lightDistance=5.0,
                lightAmbientCoeff=float(rng.uniform(0.35, 0.65)), lightDiffuseCoeff=float(rng.uniform(0.35, 0.65)),
                lightSpecularCoeff=float(rng.uniform(0.05, 0.35)),
                shadow=int(rng.random() < config.shadow_probability))


def _background(pb, ground: int, rng: np.random.Generator) -> None:
    rgb = rng.uniform(0.15, 0.95, 3)
    pb.changeVisualShape(ground, -1, rgbaColor=[*rgb.tolist(), 1.0], specularColor=[0.05] * 3)


def _snap(pb, width, height, eye, target, fov, config, light) -> tuple[np.ndarray, np.ndarray]:
    view = pb.computeViewMatrix(list(eye), list(target), [0, 0, 1])
    proj = pb.computeProjectionMatrixFOV(fov, width / height, config.near_m, config.far_m)
    _, _, rgba, _depth, seg = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER, **light)
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()
    return rgb, np.asarray(seg, dtype=np.int64).reshape(height, width)


def _orbit_eye(target, distance, azimuth, elevation):
    return [target[0] + distance * math.cos(elevation) * math.cos(azimuth),
            target[1] + distance * math.cos(elevation) * math.sin(azimuth),
            target[2] + distance * math.sin(elevation)]


def render_object_views(spec: ObjectSpec, rng: np.random.Generator, views: int,
                        config: CameraConfig | None = None) -> list[np.ndarray]:
    """``views`` RGB crops (crop_size²) of one object: random yaw, camera orbit, light, background."""
    config = config or CameraConfig()
    out = []
    with _render_client() as (pb, ground):
        body = create_body(pb, spec, physics=False).body
        for _ in range(views):
            place_on_ground(pb, body, yaw=float(rng.uniform(0, 2 * math.pi)))
            _background(pb, ground, rng)
            lo, hi = pb.getAABB(body, -1)
            for link in range(pb.getNumJoints(body)):
                llo, lhi = pb.getAABB(body, link)
                lo, hi = np.minimum(lo, llo), np.maximum(hi, lhi)
            target = (np.asarray(lo) + np.asarray(hi)) / 2
            az = rng.uniform(0, 2 * math.pi)
            el = math.radians(rng.uniform(*config.crop_elevation_deg))
            # Fixed distance, except that the camera never sits inside a big object (tables, cabinets).
            distance = max(config.crop_distance_m, 0.6 * float(np.linalg.norm(np.asarray(hi) - np.asarray(lo))))
            eye = _orbit_eye(target, distance, az, el)
            rgb, _ = _snap(pb, config.crop_size, config.crop_size, eye, target, config.crop_fov_deg, config,
                           _random_light(rng, config))
            out.append(rgb)
    return out


def render_object_scene_crops(spec: ObjectSpec, rng: np.random.Generator, views: int,
                              config: CameraConfig | None = None) -> list[np.ndarray]:
    """``views`` crops of one object as a robot's detector box would cut it from a scene frame.

    Why: the runtime crops detector boxes out of scene frames (tight boxes, scene camera,
    scene distance), which look unlike fixed-distance object crops; training on both kinds
    keeps the deployed path in distribution. Crops keep their own size (resized later).
    """
    config = config or CameraConfig()
    out = []
    ex, ey = config.scene_extent_m
    with _render_client() as (pb, ground):
        body = create_body(pb, spec, physics=False).body
        for _ in range(views):
            place_on_ground(pb, body, yaw=float(rng.uniform(0, 2 * math.pi)))
            pos, orn = pb.getBasePositionAndOrientation(body)
            pb.resetBasePositionAndOrientation(
                body, [rng.uniform(-ex / 2, ex / 2), rng.uniform(-ey / 2, ey / 2), pos[2]], orn)
            _background(pb, ground, rng)
            az = -math.pi / 2 + rng.uniform(-0.4, 0.4)
            el = math.radians(rng.uniform(*config.scene_elevation_deg))
            eye = _orbit_eye([0, 0, 0.05], config.scene_distance_m, az, el)
            rgb, seg = _snap(pb, config.scene_width, config.scene_height, eye, [0, 0, 0.05], config.scene_fov_deg,
                             config, _random_light(rng, config))
            ys, xs = np.nonzero(((seg & ((1 << 24) - 1)) == body) & (seg >= 0))
            if len(xs) < 20:  # off-frame: fall back to the middle of the frame
                h, w = rgb.shape[:2]
                out.append(np.ascontiguousarray(rgb[h // 4:3 * h // 4, w // 4:3 * w // 4]))
                continue
            out.append(np.ascontiguousarray(rgb[ys.min():ys.max() + 1, xs.min():xs.max() + 1]))
    return out


def _place_scene(pb, bodies: list[int], rng: np.random.Generator, config: CameraConfig) -> None:
    """Non-overlapping placement (bounded rejection sampling; falls back to a row)."""
    placed: list[tuple[float, float, float]] = []
    ex, ey = config.scene_extent_m
    for i, body in enumerate(bodies):
        place_on_ground(pb, body, yaw=float(rng.uniform(0, 2 * math.pi)))
        lo, hi = pb.getAABB(body, -1)
        radius = 0.5 * math.hypot(hi[0] - lo[0], hi[1] - lo[1])
        for _attempt in range(50):
            x, y = rng.uniform(-ex / 2, ex / 2), rng.uniform(-ey / 2, ey / 2)
            if all(math.hypot(x - px, y - py) > radius + pr for px, py, pr in placed):
                break
        else:
            x, y = -ex / 2 + i * ex / max(len(bodies) - 1, 1), 0.0
        placed.append((x, y, radius))
        pos, orn = pb.getBasePositionAndOrientation(body)
        pb.resetBasePositionAndOrientation(body, [x, y, pos[2]], orn)


def render_scene(specs: list[ObjectSpec], rng: np.random.Generator, config: CameraConfig | None = None,
                 jitter_frames: int = 1) -> list[SceneImage]:
    """Render a scene of several objects at scene resolution; boxes come from the segmentation mask.

    ``jitter_frames`` > 1 renders the same scene from slightly moved camera poses (a moving robot head).
    """
    config = config or CameraConfig()
    frames = []
    with _render_client() as (pb, ground):
        bodies = [create_body(pb, s, physics=False).body for s in specs]
        _place_scene(pb, bodies, rng, config)
        _background(pb, ground, rng)
        light = _random_light(rng, config)
        az0 = -math.pi / 2 + rng.uniform(-0.4, 0.4)
        el0 = math.radians(rng.uniform(*config.scene_elevation_deg))
        for _ in range(jitter_frames):
            az = az0 + rng.uniform(-0.05, 0.05)
            el = el0 + rng.uniform(-0.03, 0.03)
            eye = _orbit_eye([0, 0, 0.05], config.scene_distance_m, az, el)
            rgb, seg = _snap(pb, config.scene_width, config.scene_height, eye, [0, 0, 0.05], config.scene_fov_deg,
                             config, light)
            body_of = seg & ((1 << 24) - 1)
            boxes, slots = [], []
            for slot, body in enumerate(bodies):
                ys, xs = np.nonzero((body_of == body) & (seg >= 0))
                if len(xs) < 20:  # hidden or off-frame
                    continue
                boxes.append([int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1])
                slots.append(slot)
            frames.append(SceneImage(rgb, boxes, slots))
    return frames


def encode_png(rgb: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
