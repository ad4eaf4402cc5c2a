"""Object catalogue of the affordance world: materials, object types and body construction.

Why this exists: the labels must come from physics, and physics needs believable mass,
friction and size. pybullet_data's files carry placeholder physics (every random_urdf is
0.1 kg with unit inertia, the mug collides as a solid cylinder, duck/teddy/bunny are
Y-up), so every object here is rebuilt in code: mass = material density × volume,
concave meshes are decomposed with V-HACD (cached), Y-up meshes are turned Z-up, and
size and material are sampled per type so that size- and mass-dependent labels vary
*within* a type (type alone must not predict the label). Materials keep a consistent
look (colour family, shininess) so that mass is visible in the image.

A sampled object is an :class:`ObjectSpec` (JSON-serialisable, hashable); a spec turns
into a :class:`BodyPlan` (parts, links, joints) and ``create_body`` builds that plan in a
pybullet client. Nothing here imports pybullet at module import time.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import cast

import numpy as np

from ..errors import UserInputError

log = logging.getLogger(__name__)

# ----------------------------------------------------------------------------- materials


@dataclass(frozen=True)
class Material:
    """Physical constants and a consistent look (colour family + shininess)."""

    name: str
    density: float  # kg/m^3
    friction: float  # lateral friction (bullet multiplies the two bodies' values)
    restitution: float
    rolling_friction: float  # bullet's rolling resistance (a length, ~ c_rr × radius): keep it tiny
    palette: tuple[tuple[float, float, float], ...]  # base colours of this material
    jitter: float  # uniform ± jitter applied per channel
    specular: float  # 0 (matte) .. 1 (shiny); metals are shiny

    def sample_rgba(self, rng: np.random.Generator) -> tuple[float, float, float, float]:
        base = np.asarray(self.palette[int(rng.integers(len(self.palette)))], dtype=float)
        rgb = np.clip(base + rng.uniform(-self.jitter, self.jitter, 3), 0.0, 1.0)
        return (round(float(rgb[0]), 4), round(float(rgb[1]), 4), round(float(rgb[2]), 4), 1.0)


MATERIALS: dict[str, Material] = {
    m.name: m
    for m in (
        Material("foam", 60.0, 0.8, 0.1, 0.0006, ((0.95, 0.92, 0.55), (0.98, 0.80, 0.85)), 0.04, 0.0),
        Material("cardboard", 300.0, 0.6, 0.1, 0.0004, ((0.70, 0.55, 0.36),), 0.05, 0.0),
        Material("wood", 650.0, 0.5, 0.3, 0.0002, ((0.55, 0.36, 0.18), (0.72, 0.55, 0.34)), 0.05, 0.05),
        Material("plastic", 1050.0, 0.35, 0.5, 0.0001,
                 ((0.85, 0.12, 0.12), (0.12, 0.35, 0.85), (0.95, 0.80, 0.10), (0.15, 0.70, 0.25)), 0.06, 0.5),
        Material("rubber", 1200.0, 1.0, 0.7, 0.0003, ((0.12, 0.12, 0.13), (0.25, 0.20, 0.18)), 0.03, 0.1),
        Material("ceramic", 2300.0, 0.45, 0.2, 0.0001, ((0.93, 0.92, 0.88), (0.85, 0.88, 0.92)), 0.03, 0.8),
        Material("stone", 2600.0, 0.7, 0.1, 0.0002, ((0.45, 0.44, 0.42),), 0.05, 0.05),
        Material("metal", 7800.0, 0.4, 0.3, 5e-05, ((0.62, 0.64, 0.68), (0.50, 0.52, 0.55)), 0.04, 1.0),
    )
}

# ----------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class ObjectSpec:
    """One sampled object: enough to rebuild it exactly in any process."""

    object_type: str
    material: str
    size: float  # characteristic size in metres (see the type's description)
    rgba: tuple[float, float, float, float]
    params: tuple[tuple[str, float], ...] = ()  # type-specific shape parameters, sorted

    def param(self, name: str, default: float | None = None) -> float:
        for k, v in self.params:
            if k == name:
                return v
        if default is None:
            raise KeyError(f"{self.object_type} spec has no parameter {name!r}")
        return default

    def to_dict(self) -> dict:
        d = asdict(self)
        d["rgba"] = list(self.rgba)
        d["params"] = dict(self.params)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ObjectSpec:
        return cls(object_type=str(d["object_type"]), material=str(d["material"]), size=float(d["size"]),
                   rgba=cast("tuple[float, float, float, float]", tuple(float(x) for x in d["rgba"])),
                   params=tuple(sorted((str(k), float(v)) for k, v in dict(d.get("params", {})).items())))


# ----------------------------------------------------------------------------- body plans


@dataclass
class Part:
    """One rigid shape inside a link. ``volume`` is the *material* volume (shells are thin)."""

    geom: str  # box | sphere | cylinder | capsule | mesh | hull
    dims: tuple[float, ...] = ()  # box: half extents; sphere: (r,); cylinder/capsule: (r, length)
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    orn: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    rgba: tuple[float, float, float, float] = (0.5, 0.5, 0.5, 1.0)
    volume: float = 0.0
    visual_file: str = ""
    collision_file: str = ""
    mesh_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vertices: tuple = ()  # hull: convex vertices (collision and visual)
    indices: tuple = ()  # hull: visual triangle indices


@dataclass
class LinkPlan:
    """A child link; ``parent`` is 0 for the base or k for the k-th link (pybullet's 1-based rule)."""

    parts: list[Part]
    joint: str  # fixed | prismatic | revolute
    origin: tuple[float, float, float]  # joint frame (= link frame) in the parent's link frame
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    limits: tuple[float, float] = (0.0, 0.0)
    parent: int = 0


@dataclass
class BodyPlan:
    """Everything ``create_body`` needs, plus the facts label tests need (handle, joint)."""

    base: list[Part]
    links: list[LinkPlan] = field(default_factory=list)
    handle_link: int | None = None  # pybullet link index carrying the handle
    handle_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # handle point in that link's frame
    open_direction: tuple[float, float, float] = (1.0, 0.0, 0.0)  # pull direction in the link frame
    open_joint: int | None = None


# ----------------------------------------------------------------------------- mesh assets


def data_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def cache_dir() -> Path:
    """Where derived assets (V-HACD decompositions, probe results) live; A4D_WORLD_CACHE overrides."""
    env = os.environ.get("A4D_WORLD_CACHE")
    if env:
        root = Path(env)
    else:
        root = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "a4d_edge" / "world"
    root.mkdir(parents=True, exist_ok=True)
    return root


Y_UP_TO_Z_UP = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))  # +90° about x: y → z
_R_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class MeshAsset:
    visual: str  # path relative to pybullet_data
    collision: str  # relative path, or "vhacd" (decompose the visual mesh), or "" (convex hull of visual)
    y_up: bool


@dataclass(frozen=True)
class MeshStats:
    """Geometry of a mesh in Z-up file units: bounding box, volume and centroid."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]
    volume: float
    centroid: tuple[float, float, float]

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.hi) - np.asarray(self.lo)


@functools.lru_cache(maxsize=64)
def mesh_stats(path: str, y_up: bool) -> MeshStats:
    """Parse an OBJ: bbox, enclosed volume (signed tetrahedra) and volume centroid, Z-up."""
    verts: list[list[float]] = []
    tris: list[tuple[int, int, int]] = []
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                verts.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(tok.split("/")[0]) for tok in line.split()[1:]]
                idx = [i - 1 if i > 0 else len(verts) + i for i in idx]
                for k in range(1, len(idx) - 1):
                    tris.append((idx[0], idx[k], idx[k + 1]))
    v = np.asarray(verts, dtype=float)
    if y_up:
        v = v @ _R_Y_UP.T
    t = np.asarray(tris, dtype=int)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    vol = float(signed.sum())
    if abs(vol) < 1e-12:
        centroid = v.mean(axis=0)
    else:
        centroid = ((a + b + c) / 4.0 * signed[:, None]).sum(axis=0) / vol
    lo, hi = v.min(axis=0), v.max(axis=0)
    centroid = np.clip(centroid, lo, hi)  # open meshes can push the estimate outside; keep it inside
    return MeshStats(tuple(lo), tuple(hi), abs(vol), tuple(centroid))


def _run_quiet_subprocess(code: str, timeout_s: float) -> bool:
    """Run risky pybullet work in a child so a segfault or C-level stdout spam stays there."""
    try:
        r = subprocess.run([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False
    return r.returncode == 0


def vhacd_file(visual_rel: str) -> str:
    """Concave collision for a mesh: V-HACD decomposition, computed once and cached (atomic rename)."""
    src = data_path() / visual_rel
    digest = hashlib.sha256(src.read_bytes()).hexdigest()[:12]
    out = cache_dir() / f"vhacd_{src.stem}_{digest}.obj"
    if out.is_file():
        return str(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp.obj")
    code = (
        "import pybullet as p\n"
        f"p.connect(p.DIRECT)\n"
        f"p.vhacd({str(src)!r}, {str(tmp)!r}, {str(tmp) + '.log'!r}, resolution=100000, concavity=0.001,"
        " maxNumVerticesPerCH=32)\n"
    )
    log.info("decomposing %s with V-HACD (once; cached in %s)", visual_rel, out.parent)
    ok = _run_quiet_subprocess(code, timeout_s=120)
    Path(str(tmp) + ".log").unlink(missing_ok=True)
    if not ok or not tmp.is_file():
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"V-HACD failed for {src}")
    os.replace(tmp, out)
    return str(out)


def probe_mesh_ok(rel: str) -> bool:
    """Load a mesh in a subprocess once (some pybullet_data files crash the engine); cache the verdict."""
    path = cache_dir() / "probe_results.json"
    try:
        results = json.loads(path.read_text())
    except (OSError, ValueError):
        results = {}
    if rel in results:
        return bool(results[rel])
    full = str(data_path() / rel)
    code = ("import pybullet as p\np.connect(p.DIRECT)\n"
            f"c=p.createCollisionShape(p.GEOM_MESH, fileName={full!r})\nassert c >= 0\n"
            f"v=p.createVisualShape(p.GEOM_MESH, fileName={full!r})\nassert v >= 0\n"
            "b=p.createMultiBody(1, c, v)\n[p.stepSimulation() for _ in range(10)]\n")
    ok = _run_quiet_subprocess(code, timeout_s=60)
    results[rel] = ok
    from ..fsutil import atomic_write_text

    try:
        fresh = json.loads(path.read_text())
    except (OSError, ValueError):
        fresh = {}
    fresh.update(results)
    atomic_write_text(path, json.dumps(fresh, indent=1, sort_keys=True))
    return ok


MESHES: dict[str, MeshAsset] = {
    "duck": MeshAsset("duck.obj", "duck_vhacd.obj", y_up=True),
    "teddy": MeshAsset("teddy2_VHACD_CHs.obj", "teddy2_VHACD_CHs.obj", y_up=True),
    "mug": MeshAsset("objects/mug.obj", "vhacd", y_up=False),
    "bunny": MeshAsset("bunny.obj", "", y_up=True),
    "torus": MeshAsset("torus/torus_textured.obj", "vhacd", y_up=True),
    "lego": MeshAsset("lego/lego.obj", "", y_up=True),
    "toy_prism": MeshAsset("toys/prism.obj", "", y_up=True),
}
# A few random_urdfs blobs (each probed in a subprocess before first use).
BLOB_IDS = (3, 17, 42, 101, 250, 512, 777, 903)


def _blob_asset(blob: int) -> MeshAsset:
    rel = f"random_urdfs/{blob:03d}/{blob:03d}.obj"
    return MeshAsset(rel, "", y_up=False)


def mesh_part(asset: MeshAsset, size: float, rgba) -> Part:
    """A mesh scaled so its largest Z-up extent is ``size``, centred on its volume centroid."""
    full = str(data_path() / asset.visual)
    st = mesh_stats(full, asset.y_up)
    s = size / float(st.extent.max())
    if asset.collision == "vhacd":
        col = vhacd_file(asset.visual)
    elif asset.collision:
        col = str(data_path() / asset.collision)
    else:
        col = full
    # Collision/visual frames: rotate (if Y-up) and shift so the centroid is at the link origin.
    c = np.asarray(st.centroid) * s  # centroid already in Z-up coordinates
    return Part("mesh", pos=tuple(-c), orn=Y_UP_TO_Z_UP if asset.y_up else (0.0, 0.0, 0.0, 1.0),
                rgba=rgba, volume=st.volume * s ** 3, visual_file=full, collision_file=col,
                mesh_scale=(s, s, s))


# ----------------------------------------------------------------------------- primitive helpers


def box(hx, hy, hz, pos=(0.0, 0.0, 0.0), rgba=(0.5, 0.5, 0.5, 1.0), orn=(0.0, 0.0, 0.0, 1.0)) -> Part:
    return Part("box", (hx, hy, hz), tuple(pos), orn, rgba, 8 * hx * hy * hz)


def _center_parts(parts: list[Part]) -> tuple[list[Part], np.ndarray]:
    """Shift parts so their volume centroid is the origin (base COM = base frame, no pybullet ambiguity)."""
    vols = np.array([p.volume for p in parts])
    pos = np.array([p.pos for p in parts])
    c = (vols[:, None] * pos).sum(0) / max(vols.sum(), 1e-12)
    out = []
    for p in parts:
        q = Part(**{**p.__dict__})
        q.pos = tuple(np.asarray(p.pos) - c)
        out.append(q)
    return out, c


def _bump(length: float, width: float, height: float, rgba, top_fraction: float = 0.4) -> Part:
    """A ramp you can drive over: up-slope, flat top, down-slope (a convex trapezoidal prism along x)."""
    L, W, H, T = length / 2, width / 2, height, length * top_fraction / 2
    v = [(-L, -W, 0), (L, -W, 0), (T, -W, H), (-T, -W, H), (-L, W, 0), (L, W, 0), (T, W, H), (-T, W, H)]
    idx = (0, 2, 1, 0, 3, 2, 4, 5, 6, 4, 6, 7, 0, 1, 5, 0, 5, 4, 3, 7, 6, 3, 6, 2, 0, 4, 7, 0, 7, 3, 1, 2, 6, 1, 6, 5)
    area = (length + 2 * T) / 2 * H
    cz = H * (length + 4 * T) / (3 * (length + 2 * T))  # centroid height of a trapezoid
    v = [(x, y, z - cz) for x, y, z in v]
    return Part("hull", rgba=rgba, volume=area * width, vertices=tuple(v), indices=idx)


# ----------------------------------------------------------------------------- object types


@dataclass(frozen=True)
class ObjectType:
    name: str
    description: str  # what ``size`` means and why the ranges are what they are
    size_range: tuple[float, float]
    materials: tuple[str, ...]
    build: Callable[[ObjectSpec], BodyPlan]
    sample_params: Callable[[np.random.Generator], dict] = lambda rng: {}
    articulated: bool = False


HANDLE_RGBA = (0.15, 0.15, 0.17, 1.0)


def _mesh_builder(name: str):
    def build(spec: ObjectSpec) -> BodyPlan:
        return BodyPlan(base=[mesh_part(MESHES[name], spec.size, spec.rgba)])

    return build


def _build_blob(spec: ObjectSpec) -> BodyPlan:
    blob = int(spec.param("blob"))
    return BodyPlan(base=[mesh_part(_blob_asset(blob), spec.size, spec.rgba)])


def _build_cuboid(ratio: tuple[float, float, float]):
    """Boxes with a fixed aspect ratio (jenga, domino); ``size`` is the longest side."""
    def build(spec: ObjectSpec) -> BodyPlan:
        r = np.asarray(ratio) / max(ratio) * spec.size / 2
        return BodyPlan(base=[box(r[0], r[1], r[2], rgba=spec.rgba)])

    return build


def _build_cube(spec: ObjectSpec) -> BodyPlan:
    h = spec.size / 2
    return BodyPlan(base=[box(h, h, h, rgba=spec.rgba)])


def _build_box(spec: ObjectSpec) -> BodyPlan:
    """A closed box; cardboard boxes are shells (wall 4 mm), others solid."""
    hx = spec.size / 2
    hy = hx * spec.param("depth_ratio")
    hz = hx * spec.param("height_ratio")
    part = box(hx, hy, hz, rgba=spec.rgba)
    if spec.material == "cardboard":
        t = 0.004
        part.volume = 8 * hx * hy * hz - 8 * (hx - t) * (hy - t) * (hz - t)
    return BodyPlan(base=[part])


def _build_ball(spec: ObjectSpec) -> BodyPlan:
    r = spec.size / 2
    vol = 4 / 3 * math.pi * r ** 3
    if spec.param("hollow") > 0.5:  # a hollow ball (plastic/rubber shell 3 mm)
        vol -= 4 / 3 * math.pi * max(r - 0.003, 0.0) ** 3
    return BodyPlan(base=[Part("sphere", (r,), volume=vol, rgba=spec.rgba)])


def _build_can(spec: ObjectSpec) -> BodyPlan:
    """An upright closed cylinder (tin can): a thin shell, so even metal cans are light."""
    r = spec.size / 2
    h = r * 2 * spec.param("height_ratio")
    t = 0.0015 if spec.material == "metal" else 0.004
    vol = math.pi * r * r * h - math.pi * (r - t) ** 2 * (h - 2 * t)
    return BodyPlan(base=[Part("cylinder", (r, h), volume=vol, rgba=spec.rgba)])


_LYING = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))  # axis along y


def _build_log(spec: ObjectSpec) -> BodyPlan:
    """A solid cylinder lying on its side (rolling pin, log, pipe); ``size`` is the diameter."""
    r = spec.size / 2
    length = spec.size * spec.param("length_ratio")
    return BodyPlan(base=[Part("cylinder", (r, length), orn=_LYING, volume=math.pi * r * r * length, rgba=spec.rgba)])


def _build_capsule(spec: ObjectSpec) -> BodyPlan:
    r = spec.size / 2
    length = spec.size * spec.param("length_ratio")
    vol = math.pi * r * r * length + 4 / 3 * math.pi * r ** 3
    return BodyPlan(base=[Part("capsule", (r, length), orn=_LYING, volume=vol, rgba=spec.rgba)])


def _open_box_parts(hx, hy, height, wall, rgba, flare=0.0) -> list[Part]:
    """Floor + four walls (optionally tilted outward by ``flare`` rad): an open container from boxes."""
    parts = [box(hx, hy, wall / 2, (0, 0, wall / 2), rgba)]
    hz = height / 2
    dx = math.sin(flare) * hz
    q = lambda ax, ang: tuple([math.sin(ang / 2) * a for a in ax] + [math.cos(ang / 2)])  # noqa: E731
    parts += [
        box(wall / 2, hy + dx, hz, (hx + dx, 0, hz), rgba, q((0, 1, 0), flare)),
        box(wall / 2, hy + dx, hz, (-hx - dx, 0, hz), rgba, q((0, 1, 0), -flare)),
        box(hx + dx, wall / 2, hz, (0, hy + dx, hz), rgba, q((1, 0, 0), -flare)),
        box(hx + dx, wall / 2, hz, (0, -hy - dx, hz), rgba, q((1, 0, 0), flare)),
    ]
    return parts


def _build_bin(spec: ObjectSpec) -> BodyPlan:
    hx = spec.size / 2
    hy = hx * spec.param("depth_ratio")
    height = spec.size * spec.param("height_ratio")
    parts, _ = _center_parts(_open_box_parts(hx, hy, height, 0.006, spec.rgba))
    return BodyPlan(base=parts)


def _build_tray(spec: ObjectSpec) -> BodyPlan:
    """A flat tray with low flared rims (like pybullet_data's traybox, but sized and massed)."""
    hx = spec.size / 2
    hy = hx * spec.param("depth_ratio")
    height = spec.param("rim_height")
    parts, _ = _center_parts(_open_box_parts(hx, hy, height, 0.005, spec.rgba, flare=0.5))
    return BodyPlan(base=parts)


def _build_table(spec: ObjectSpec) -> BodyPlan:
    hx = spec.size / 2
    hy = hx * spec.param("depth_ratio")
    height = spec.size * spec.param("height_ratio")
    top_t = 0.03
    leg = 0.025
    parts = [box(hx, hy, top_t / 2, (0, 0, height - top_t / 2), spec.rgba)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(box(leg, leg, (height - top_t) / 2,
                             (sx * (hx - leg), sy * (hy - leg), (height - top_t) / 2), spec.rgba))
    parts, _ = _center_parts(parts)
    return BodyPlan(base=parts)


def _build_drawer_cabinet(spec: ObjectSpec) -> BodyPlan:
    """A cabinet (open-front carcass) with one drawer on a prismatic joint along +x and a handle.

    The joint's friction (``drawer_friction``, N) decides whether 10 N opens it: free vs stuck
    drawers of the same look, so openable is balanced within the type.
    """
    hx = spec.size / 2  # depth / 2 (x is the pull direction)
    hy = hx * spec.param("width_ratio")
    hz = hx * spec.param("height_ratio")
    w = 0.012
    carcass = [
        box(hx, hy, w / 2, (0, 0, w / 2), spec.rgba),  # bottom
        box(hx, hy, w / 2, (0, 0, 2 * hz - w / 2), spec.rgba),  # top
        box(w / 2, hy, hz, (-hx + w / 2, 0, hz), spec.rgba),  # back
        box(hx, w / 2, hz, (0, hy - w / 2, hz), spec.rgba),
        box(hx, w / 2, hz, (0, -hy + w / 2, hz), spec.rgba),
    ]
    carcass, c = _center_parts(carcass)
    # Drawer: an open box slightly smaller than the cavity, front panel flush with x = +hx.
    dx, dy, dh = hx - w, hy - w - 0.003, 2 * hz - 2 * w - 0.006
    drawer = _open_box_parts(dx - 0.004, dy, dh * 0.8, 0.006, spec.rgba)
    drawer.append(box(0.006, hy - w, hz - w, (dx - 0.004 + 0.006, 0, hz - w), spec.rgba))  # front panel
    handle_x = dx - 0.004 + 0.012 + 0.015
    drawer.append(box(0.015, min(0.05, dy * 0.5), 0.008, (handle_x, 0, hz - w), HANDLE_RGBA))
    drawer, dc = _center_parts(drawer)
    origin = tuple(np.array([0.0, 0.0, w + 0.003]) + dc - c)
    travel = 2 * dx * 0.8
    link = LinkPlan(parts=drawer, joint="prismatic", origin=origin, axis=(1, 0, 0), limits=(0.0, travel))
    handle = tuple(np.array([handle_x + 0.015, 0.0, hz - w]) - dc)
    return BodyPlan(base=carcass, links=[link], handle_link=0, handle_pos=handle,
                    open_direction=(1.0, 0.0, 0.0), open_joint=0)


def _build_lid_box(spec: ObjectSpec) -> BodyPlan:
    """An open box with a lid on a revolute hinge at the back edge; ``lid_friction`` is hinge friction (N·m)."""
    hx = spec.size / 2
    hy = hx * spec.param("depth_ratio")
    height = spec.size * spec.param("height_ratio")
    w = 0.008
    body, c = _center_parts(_open_box_parts(hx, hy, height, w, spec.rgba))
    # Lid link frame at the hinge (back edge x = -hx, top z = height); lid extends along +x.
    lid = [box(hx + w / 2, hy + w / 2, w / 2, (hx + w / 2, 0, w / 2), spec.rgba),
           box(0.01, 0.03, 0.006, (2 * hx + w + 0.01, 0, w / 2), HANDLE_RGBA)]
    origin = tuple(np.array([-hx - w / 2, 0.0, height]) - c)
    link = LinkPlan(parts=lid, joint="revolute", origin=origin, axis=(0, -1, 0), limits=(0.0, math.pi / 2))
    return BodyPlan(base=body, links=[link], handle_link=0, handle_pos=(2 * hx + w + 0.01, 0.0, w / 2),
                    open_direction=(0.0, 0.0, 1.0), open_joint=0)


def _build_slab(spec: ObjectSpec) -> BodyPlan:
    """A thin board or mat lying flat; ``size`` is its length, thickness is a parameter."""
    hx = spec.size / 2
    hy = hx * spec.param("width_ratio")
    return BodyPlan(base=[box(hx, hy, spec.param("thickness") / 2, rgba=spec.rgba)])


def _build_ramp(spec: ObjectSpec) -> BodyPlan:
    """Up-slope, flat top, down-slope along x; ``slope`` (rad) decides whether a robot gets over it."""
    height = spec.size * 0.3 * math.tan(spec.param("slope"))
    return BodyPlan(base=[_bump(spec.size, spec.size * spec.param("width_ratio"), height, spec.rgba)])


def _build_stairs(spec: ObjectSpec) -> BodyPlan:
    """Steps up then down along x (a step platform); ``size`` is the total run, ``step_height`` each rise."""
    n = int(spec.param("steps"))
    heights = [k + 1 for k in range(n)] + [k for k in range(n - 1, 0, -1)]
    run = spec.size / len(heights)
    hy = spec.size * spec.param("width_ratio") / 2
    rise = spec.param("step_height")
    parts = [box(run / 2, hy, rise * h / 2, (-spec.size / 2 + run * (k + 0.5), 0, rise * h / 2), spec.rgba)
             for k, h in enumerate(heights)]
    parts, _ = _center_parts(parts)
    return BodyPlan(base=parts)


def _u(lo, hi):
    return lambda rng: float(rng.uniform(lo, hi))


def _params(**samplers):
    return lambda rng: {k: round(f(rng), 5) for k, f in samplers.items()}


SOLIDS = ("foam", "wood", "plastic", "rubber", "metal", "stone")

OBJECT_TYPES: dict[str, ObjectType] = {
    t.name: t
    for t in (
        ObjectType("duck", "rubber-duck mesh; size = length", (0.05, 0.22), ("rubber", "plastic", "foam", "metal"),
                   _mesh_builder("duck")),
        ObjectType("teddy", "teddy bear mesh; size = height", (0.08, 0.40), ("foam", "plastic", "rubber", "wood"),
                   _mesh_builder("teddy")),
        ObjectType("mug", "mug mesh (V-HACD concave collision); size = largest extent incl. handle",
                   (0.07, 0.16), ("ceramic", "plastic", "metal"), _mesh_builder("mug")),
        ObjectType("bunny", "Stanford-bunny mesh; size = largest extent", (0.06, 0.30), SOLIDS,
                   _mesh_builder("bunny")),
        ObjectType("torus", "ring lying flat (V-HACD keeps the hole); size = outer diameter", (0.08, 0.45),
                   ("rubber", "wood", "metal", "foam", "stone"), _mesh_builder("torus")),
        ObjectType("lego", "toy brick mesh; size = longest side", (0.02, 0.16), ("plastic", "wood", "foam"),
                   _mesh_builder("lego")),
        ObjectType("toy_prism", "triangular toy prism; size = longest side", (0.03, 0.20),
                   ("plastic", "wood", "foam", "metal"), _mesh_builder("toy_prism")),
        ObjectType("blob", "random_urdfs blob (one of a few probed ids); size = largest extent", (0.04, 0.25),
                   SOLIDS, _build_blob, lambda rng: {"blob": float(BLOB_IDS[int(rng.integers(len(BLOB_IDS)))])}),
        ObjectType("jenga", "jenga block 15:5:3; size = length", (0.06, 0.30), ("wood", "plastic", "foam", "stone"),
                   _build_cuboid((15, 5, 3))),
        ObjectType("domino", "domino 2:1:0.25 lying flat; size = length", (0.04, 0.25), ("plastic", "wood", "stone"),
                   _build_cuboid((2, 1, 0.25))),
        ObjectType("cube", "cube; size = side", (0.03, 0.20), ("foam", "wood", "plastic", "metal", "stone"),
                   _build_cube),
        ObjectType("ball", "sphere, solid or a 3 mm shell; size = diameter", (0.03, 0.30),
                   ("rubber", "plastic", "foam", "wood", "metal"), _build_ball,
                   _params(hollow=lambda rng: float(rng.random() < 0.5))),
        ObjectType("box", "closed box (cardboard = 4 mm shell); size = length", (0.06, 0.50),
                   ("cardboard", "wood", "plastic", "metal"), _build_box,
                   _params(depth_ratio=_u(0.5, 1.0), height_ratio=_u(0.4, 1.0))),
        ObjectType("can", "upright closed can (thin shell); size = diameter", (0.04, 0.16),
                   ("metal", "plastic", "cardboard"), _build_can, _params(height_ratio=_u(0.8, 2.0))),
        ObjectType("log", "solid cylinder lying on its side; size = diameter", (0.025, 0.25),
                   ("wood", "plastic", "metal", "foam"), _build_log, _params(length_ratio=_u(1.5, 4.0))),
        ObjectType("capsule", "pill shape lying on its side; size = diameter", (0.02, 0.18),
                   ("plastic", "rubber", "metal", "foam"), _build_capsule, _params(length_ratio=_u(0.8, 2.5))),
        ObjectType("bin", "open box (floor + 4 walls, 6 mm); size = length", (0.08, 0.50),
                   ("plastic", "metal", "cardboard", "wood"), _build_bin,
                   _params(depth_ratio=_u(0.5, 1.0), height_ratio=_u(0.25, 0.9))),
        ObjectType("tray", "flat tray with flared rims; size = length", (0.12, 0.60),
                   ("plastic", "metal", "wood"), _build_tray,
                   _params(depth_ratio=_u(0.5, 1.0), rim_height=_u(0.015, 0.05))),
        ObjectType("table", "table (top + 4 legs); size = top length", (0.35, 0.90), ("wood", "metal"), _build_table,
                   _params(depth_ratio=_u(0.5, 1.0), height_ratio=_u(0.5, 0.9))),
        ObjectType("drawer_cabinet", "cabinet with a prismatic drawer + handle; size = depth", (0.20, 0.50),
                   ("wood", "metal", "plastic"), _build_drawer_cabinet,
                   _params(width_ratio=_u(0.8, 1.6), height_ratio=_u(0.5, 1.0),
                           drawer_friction=lambda rng: float(rng.choice([rng.uniform(0.0, 4.0),
                                                                          rng.uniform(15.0, 60.0)]))),
                   articulated=True),
        ObjectType("lid_box", "open box with a hinged lid + handle; size = length", (0.10, 0.45),
                   ("wood", "plastic", "metal", "cardboard"), _build_lid_box,
                   _params(depth_ratio=_u(0.5, 1.0), height_ratio=_u(0.3, 0.8),
                           lid_friction=lambda rng: float(rng.choice([rng.uniform(0.0, 0.1),
                                                                       rng.uniform(1.0, 4.0)]))),
                   articulated=True),
        ObjectType("slab", "thin board or mat lying flat; size = length", (0.25, 0.70),
                   ("wood", "rubber", "foam", "metal", "stone"), _build_slab,
                   _params(width_ratio=_u(0.5, 1.0), thickness=_u(0.004, 0.045))),
        ObjectType("ramp", "drive-over ramp (up, flat, down along x); size = run", (0.20, 0.60),
                   ("wood", "metal", "stone", "plastic"), _build_ramp,
                   _params(width_ratio=_u(0.6, 1.2), slope=_u(0.08, 0.6))),
        ObjectType("stairs", "step platform (steps up then down along x); size = total run", (0.30, 0.70),
                   ("wood", "stone", "metal"), _build_stairs,
                   _params(width_ratio=_u(0.6, 1.2), steps=lambda rng: float(rng.integers(2, 4)),
                           step_height=_u(0.012, 0.045))),
    )
}


def type_names() -> list[str]:
    return list(OBJECT_TYPES)


def sample_spec(type_name: str, rng: np.random.Generator) -> ObjectSpec:
    """Sample material, size, colour and shape parameters of one object of a type."""
    if type_name not in OBJECT_TYPES:
        raise UserInputError(f"unknown object type {type_name!r}; known: {', '.join(OBJECT_TYPES)}")
    t = OBJECT_TYPES[type_name]
    material = MATERIALS[t.materials[int(rng.integers(len(t.materials)))]]
    size = round(float(rng.uniform(*t.size_range)), 5)
    params = t.sample_params(rng)
    if type_name == "blob" and not probe_mesh_ok(_blob_asset(int(params["blob"])).visual):
        params["blob"] = float(_first_good_blob())
    return ObjectSpec(type_name, material.name, size, material.sample_rgba(rng),
                      tuple(sorted((k, float(v)) for k, v in params.items())))


@functools.lru_cache(maxsize=1)
def _first_good_blob() -> int:
    for b in BLOB_IDS:
        if probe_mesh_ok(_blob_asset(b).visual):
            return b
    raise RuntimeError("no random_urdfs blob loads; check the pybullet_data install")


def build_plan(spec: ObjectSpec) -> BodyPlan:
    return OBJECT_TYPES[spec.object_type].build(spec)


def plan_mass(spec: ObjectSpec, plan: BodyPlan) -> float:
    rho = MATERIALS[spec.material].density
    vol = sum(p.volume for p in plan.base) + sum(p.volume for lk in plan.links for p in lk.parts)
    return rho * vol


# ----------------------------------------------------------------------------- pybullet construction


@dataclass
class BuiltBody:
    body: int
    spec: ObjectSpec
    plan: BodyPlan
    mass: float


def _shape_args(parts: list[Part], pb, collision: bool) -> int:
    if len(parts) == 1 and parts[0].geom == "hull":
        p0 = parts[0]
        if collision:
            return pb.createCollisionShape(pb.GEOM_MESH, vertices=list(p0.vertices))
        return pb.createVisualShape(pb.GEOM_MESH, vertices=list(p0.vertices), indices=list(p0.indices),
                                    rgbaColor=p0.rgba, specularColor=[0.1, 0.1, 0.1])
    types, half, radii, lengths, files, scales, poss, orns, rgbas = [], [], [], [], [], [], [], [], []
    geom_ids = {"box": pb.GEOM_BOX, "sphere": pb.GEOM_SPHERE, "cylinder": pb.GEOM_CYLINDER,
                "capsule": pb.GEOM_CAPSULE, "mesh": pb.GEOM_MESH}
    for p in parts:
        if p.geom == "hull":
            raise UserInputError("hull parts must be alone in their link")
        types.append(geom_ids[p.geom])
        half.append(list(p.dims) if p.geom == "box" else [0, 0, 0])
        radii.append(p.dims[0] if p.geom in ("sphere", "cylinder", "capsule") else 0.0)
        lengths.append(p.dims[1] if p.geom in ("cylinder", "capsule") else 0.0)
        files.append((p.collision_file if collision else p.visual_file) if p.geom == "mesh" else "")
        scales.append(list(p.mesh_scale))
        poss.append(list(p.pos))
        orns.append(list(p.orn))
        rgbas.append(list(p.rgba))
    if collision:
        return pb.createCollisionShapeArray(shapeTypes=types, halfExtents=half, radii=radii, lengths=lengths,
                                            fileNames=files, meshScales=scales, collisionFramePositions=poss,
                                            collisionFrameOrientations=orns)
    return pb.createVisualShapeArray(shapeTypes=types, halfExtents=half, radii=radii, lengths=lengths,
                                     fileNames=files, meshScales=scales, visualFramePositions=poss,
                                     visualFrameOrientations=orns, rgbaColors=rgbas)


def create_body(pb, spec: ObjectSpec, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0),
                physics: bool = True, visual: bool = True, plan: BodyPlan | None = None) -> BuiltBody:
    """Build a spec in the pybullet client ``pb`` (a ``bullet_client.BulletClient``).

    ``position`` is the base COM. ``physics=False`` builds a static (massless) body for rendering;
    collision shapes are still made so AABBs (placement) work.
    """
    plan = plan or build_plan(spec)
    mat = MATERIALS[spec.material]
    spec_shine = [mat.specular] * 3

    def link_mass(parts):
        return mat.density * sum(p.volume for p in parts) if physics else 0.0

    col = _shape_args(plan.base, pb, True)
    vis = _shape_args(plan.base, pb, False) if visual else -1
    kw = {}
    if plan.links:
        lk_cols, lk_vis, lk_mass, lk_pos, lk_com = [], [], [], [], []
        for lk in plan.links:
            lk_cols.append(_shape_args(lk.parts, pb, True))
            lk_vis.append(_shape_args(lk.parts, pb, False) if visual else -1)
            lk_mass.append(link_mass(lk.parts))
            lk_pos.append(list(lk.origin))
            vols = np.array([p.volume for p in lk.parts])
            com = (vols[:, None] * np.array([p.pos for p in lk.parts])).sum(0) / vols.sum()
            lk_com.append(list(com))
        jt = {"fixed": pb.JOINT_FIXED, "prismatic": pb.JOINT_PRISMATIC, "revolute": pb.JOINT_REVOLUTE}
        kw = dict(linkMasses=lk_mass, linkCollisionShapeIndices=lk_cols, linkVisualShapeIndices=lk_vis,
                  linkPositions=lk_pos, linkOrientations=[[0, 0, 0, 1]] * len(plan.links),
                  linkInertialFramePositions=lk_com, linkInertialFrameOrientations=[[0, 0, 0, 1]] * len(plan.links),
                  linkParentIndices=[lk.parent for lk in plan.links],
                  linkJointTypes=[jt[lk.joint] for lk in plan.links],
                  linkJointAxis=[list(lk.axis) for lk in plan.links])
    body = pb.createMultiBody(baseMass=link_mass(plan.base), baseCollisionShapeIndex=col,
                              baseVisualShapeIndex=vis, basePosition=list(position),
                              baseOrientation=list(orientation), **kw)
    if body < 0:
        raise RuntimeError(f"pybullet could not build {spec.object_type}")
    for link in range(-1, len(plan.links)):
        if physics:
            pb.changeDynamics(body, link, lateralFriction=mat.friction, restitution=mat.restitution,
                              rollingFriction=mat.rolling_friction, spinningFriction=mat.rolling_friction,
                              linearDamping=0.0, angularDamping=0.0)
        if visual:
            # Drop file textures (duck, torus): the material alone decides the look.
            pb.changeVisualShape(body, link, textureUniqueId=-1, specularColor=spec_shine)
    if physics:
        for j, lk in enumerate(plan.links):
            if lk.joint == "fixed":
                continue
            pb.changeDynamics(body, j, jointLowerLimit=lk.limits[0], jointUpperLimit=lk.limits[1],
                              jointLimitForce=1e4)
            friction = spec.param("drawer_friction", 0.0) if lk.joint == "prismatic" else spec.param(
                "lid_friction", 0.0)
            pb.setJointMotorControl2(body, j, pb.VELOCITY_CONTROL, targetVelocity=0.0, force=friction)
    return BuiltBody(body, spec, plan, plan_mass(spec, plan))


def rest_height(pb, body: int) -> float:
    """Base height that puts the body's lowest point just above z = 0 (AABB over all links)."""
    lo = min(pb.getAABB(body, link)[0][2] for link in range(-1, pb.getNumJoints(body)))
    pos, _ = pb.getBasePositionAndOrientation(body)
    return pos[2] - lo + 0.0005


def place_on_ground(pb, body: int, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> None:
    """Reset a body upright at (x, y) with yaw, its lowest point resting on z = 0."""
    orn = pb.getQuaternionFromEuler([0.0, 0.0, yaw])
    pb.resetBasePositionAndOrientation(body, [x, y, 5.0], orn)
    pb.resetBasePositionAndOrientation(body, [x, y, rest_height(pb, body)], orn)
