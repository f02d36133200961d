"""Scene model of the simulator: plain dataclasses of fruit, leaves, branches, block and backdrop.

World frame: metres, z up.  Every object carries its own pose; meshes are built from these
parameters only when a scene is rendered (:meth:`Scene.raycaster`), and cached per scene.
Scene edits (:meth:`Scene.without`, :meth:`Scene.with_displacements`) return new scenes, so a
picking loop can keep the original for evaluation.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

# Mesh resolutions: an ellipsoid of resolution 24 deviates < 0.1 mm from the true surface of a
# 44.5 mm fruit, far below a pixel at 0.3 m; shading uses the analytic normal anyway.
FRUIT_MESH_RESOLUTION = 24
BRANCH_MESH_RESOLUTION = 12
LEAF_SAMPLES = 9  # points along a leaf's midrib

NOT_FRUIT = -1  # id-buffer value of pixels that show no fruit
BLOCK = -2  # id-buffer value of pixels that show the exp1 block


@dataclass(eq=False)
class Fruit:
    """One citrus fruit: an ellipsoid.

    Attributes
    ----------
    id : ground-truth id, e.g. ``f07``.
    center : (3,) world, metres.
    semi_axes : (3,) a, b (equatorial), c (polar, along the fruit's local z), metres.
    rotation : (3, 3) world_R_fruit.
    color : (3,) linear RGB albedo in [0, 1].
    """

    id: str
    center: np.ndarray
    semi_axes: np.ndarray
    rotation: np.ndarray
    color: np.ndarray


@dataclass(eq=False)
class Leaf:
    """A planar, slightly folded leaf: local x along the midrib, local z its normal.

    ``center`` is the leaf's middle; ``length``/``width`` in metres; ``color`` linear RGB.
    """

    center: np.ndarray
    rotation: np.ndarray
    length: float
    width: float
    color: np.ndarray
    fold: float = 0.15  # height of the edges above the midrib, as a share of the width


@dataclass(eq=False)
class Branch:
    """A cylinder from ``start`` to ``end`` (world, metres) of ``radius``; ``color`` linear RGB."""

    start: np.ndarray
    end: np.ndarray
    radius: float
    color: np.ndarray


@dataclass(eq=False)
class Block:
    """The exp1 target: a box whose front face is ``width`` × ``height`` (metres).

    ``rotation`` is world_R_block with local x along the width, local y down the height and
    local z *into* the block (so the front face's outward normal is −z); ``center`` is the
    centre of the front face.
    """

    center: np.ndarray
    rotation: np.ndarray
    width: float = 0.088
    height: float = 0.074
    depth: float = 0.030
    color: np.ndarray = field(default_factory=lambda: np.array([0.80, 0.22, 0.02]))

    def corners(self) -> np.ndarray:
        """(4, 3) front-face corners in the world: top-left, top-right, bottom-right, bottom-left
        as a camera in front of the block sees them (local y down)."""
        w, h = self.width / 2, self.height / 2
        local = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]])
        return local @ self.rotation.T + self.center


@dataclass(eq=False)
class Backdrop:
    """A large vertical quad behind the scene: far trees (``kind='trees'``) or a wall.

    ``point`` is its centre, ``normal`` faces the cameras, ``size`` (width, height) metres.
    """

    point: np.ndarray
    normal: np.ndarray
    size: tuple[float, float] = (30.0, 4.0)
    kind: str = "trees"


@dataclass(eq=False)
class Lighting:
    """Sun and sky. ``sun_direction`` points from the scene towards the sun (unit, world)."""

    sun_direction: np.ndarray = field(default_factory=lambda: np.array([-0.35, -0.55, 0.76]))
    sun_intensity: float = 2.0
    ambient: float = 0.55
    sun_color: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.96, 0.88]))
    sky_color: np.ndarray = field(default_factory=lambda: np.array([0.55, 0.70, 1.0]))
    exposure: float = 1.0
    jitter_deg: float = 6.0  # per-view random change of the sun direction
    jitter_intensity: float = 0.12  # per-view relative change of sun and exposure


@dataclass(eq=False)
class Scene:
    """Everything the renderer draws.  Build new scenes with the edit methods; don't mutate."""

    fruits: tuple[Fruit, ...] = ()
    leaves: tuple[Leaf, ...] = ()
    branches: tuple[Branch, ...] = ()
    block: Block | None = None
    backdrop: Backdrop | None = None
    ground_z: float | None = 0.0
    lighting: Lighting = field(default_factory=Lighting)
    _raycaster: object = field(default=None, init=False, repr=False, compare=False)

    # ----- edits -------------------------------------------------------------------------
    def fruit(self, fruit_id: str) -> Fruit:
        for f in self.fruits:
            if f.id == fruit_id:
                return f
        raise KeyError(f"no fruit '{fruit_id}' in the scene")

    def without(self, fruit_ids) -> "Scene":
        """A new scene without the fruits ``fruit_ids`` (e.g. picked ones); unknown ids are an error."""
        drop = set(fruit_ids)
        unknown = drop - {f.id for f in self.fruits}
        if unknown:
            raise KeyError(f"no fruit {sorted(unknown)} in the scene")
        return dataclasses.replace(self, fruits=tuple(f for f in self.fruits if f.id not in drop))

    def with_displacements(self, offsets: dict) -> "Scene":
        """A new scene with fruit ``id`` moved by ``offsets[id]`` ((3,) world metres)."""
        unknown = set(offsets) - {f.id for f in self.fruits}
        if unknown:
            raise KeyError(f"no fruit {sorted(unknown)} in the scene")
        fruits = tuple(
            dataclasses.replace(f, center=f.center + np.asarray(offsets[f.id], float).reshape(3))
            if f.id in offsets else f for f in self.fruits)
        return dataclasses.replace(self, fruits=fruits)

    # ----- rendering support ---------------------------------------------------------------
    def raycaster(self) -> "SceneRaycaster":
        """The Open3D ray-casting scene of this scene, built once and cached."""
        if self._raycaster is None:
            self._raycaster = SceneRaycaster(self)
        return self._raycaster


# ---------------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------------

def _unit_sphere():
    import open3d as o3d
    m = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=FRUIT_MESH_RESOLUTION)
    return np.asarray(m.vertices), np.asarray(m.triangles)


def _unit_cylinder():
    """Cylinder of radius 1 from z=0 to z=1 (side only; ends are hidden in practice)."""
    n = BRANCH_MESH_RESOLUTION
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([np.cos(ang), np.sin(ang)])
    verts = np.vstack([np.column_stack([ring, np.zeros(n)]), np.column_stack([ring, np.ones(n)])])
    i = np.arange(n)
    j = (i + 1) % n
    tris = np.vstack([np.column_stack([i, j, i + n]), np.column_stack([j, j + n, i + n])])
    return verts, tris


def _leaf_template(fold: float):
    """Leaf outline in local coordinates for length 1, width 1: pointed at both ends."""
    s = np.linspace(0.0, 1.0, LEAF_SAMPLES)
    x = s - 0.5
    half = 0.5 * np.sin(np.pi * s) ** 0.75
    half[[0, -1]] = 0.0
    verts = np.vstack([np.column_stack([x, np.zeros_like(x), np.zeros_like(x)]),
                       np.column_stack([x, half, fold * half]),
                       np.column_stack([x, -half, fold * half])])
    n = LEAF_SAMPLES
    tris = []
    for k in range(n - 1):
        mid0, mid1, l0, l1, r0, r1 = k, k + 1, n + k, n + k + 1, 2 * n + k, 2 * n + k + 1
        tris += [[mid0, l0, l1], [mid0, l1, mid1], [mid0, r1, r0], [mid0, mid1, r1]]
    return verts, np.array(tris)


def _merge(parts):
    """Concatenate (verts, tris) pairs; returns verts, tris, owner index per triangle."""
    verts, tris, owner, offset = [], [], [], 0
    for k, (v, t) in enumerate(parts):
        verts.append(v)
        tris.append(t + offset)
        owner.append(np.full(len(t), k))
        offset += len(v)
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros(0, int)
    return np.vstack(verts), np.vstack(tris), np.concatenate(owner)


def _rotation_to(z_dir):
    """A rotation whose z axis is ``z_dir``."""
    z = np.asarray(z_dir, float)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


class SceneRaycaster:
    """Open3D RaycastingScene of a :class:`Scene`, with the map from hits back to objects.

    Each object category is one merged mesh (one geometry id); ``owner[kind][primitive_id]`` is
    the index of the object within its category.
    """

    KINDS = ("fruit", "leaf", "branch", "block", "ground", "backdrop")

    def __init__(self, scene: Scene):
        import open3d as o3d

        self.scene = scene
        self.raycasting = o3d.t.geometry.RaycastingScene()
        self.kind_of_geometry: dict[int, str] = {}
        self.owner: dict[str, np.ndarray] = {}
        parts = {k: [] for k in self.KINDS}

        sv, st = _unit_sphere()
        for f in scene.fruits:
            parts["fruit"].append(((sv * f.semi_axes) @ f.rotation.T + f.center, st))
        leaf_templates = {}
        for lf in scene.leaves:
            if lf.fold not in leaf_templates:
                leaf_templates[lf.fold] = _leaf_template(lf.fold)
            lv, lt = leaf_templates[lf.fold]
            scale = np.array([lf.length, lf.width, lf.width])
            parts["leaf"].append(((lv * scale) @ lf.rotation.T + lf.center, lt))
        cv, ct = _unit_cylinder()
        for b in scene.branches:
            axis = b.end - b.start
            R = _rotation_to(axis)
            scale = np.array([b.radius, b.radius, np.linalg.norm(axis)])
            parts["branch"].append(((cv * scale) @ R.T + b.start, ct))
        if scene.block is not None:
            bl = scene.block
            w, h, d = bl.width / 2, bl.height / 2, bl.depth
            corners = np.array([[x, y, z] for x in (-w, w) for y in (-h, h) for z in (0.0, d)])
            quads = [(0, 2, 6, 4), (1, 5, 7, 3), (0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6)]
            tris = np.array([t for a, b_, c, e in quads for t in ((a, b_, c), (a, c, e))])
            parts["block"].append((corners @ bl.rotation.T + bl.center, tris))
        if scene.ground_z is not None:
            e = 40.0
            v = np.array([[-e, -e, 0], [e, -e, 0], [e, e, 0], [-e, e, 0]], float)
            v[:, 2] = scene.ground_z
            parts["ground"].append((v, np.array([[0, 1, 2], [0, 2, 3]])))
        if scene.backdrop is not None:
            bd = scene.backdrop
            up = np.array([0, 0, 1.0])
            right = np.cross(up, bd.normal)
            right /= np.linalg.norm(right)
            w, h = bd.size[0] / 2, bd.size[1] / 2
            v = np.array([bd.point + sx * w * right + sz * h * up for sx, sz in
                          ((-1, -1), (1, -1), (1, 1), (-1, 1))])
            parts["backdrop"].append((v, np.array([[0, 1, 2], [0, 2, 3]])))

        for kind in self.KINDS:
            if not parts[kind]:
                continue
            verts, tris, owner = _merge(parts[kind])
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(verts.astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(tris.astype(np.int32))
            gid = self.raycasting.add_triangles(mesh)
            self.kind_of_geometry[int(gid)] = kind
            self.owner[kind] = owner
        self.geometry_of_kind = {k: g for g, k in self.kind_of_geometry.items()}

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> dict:
        """Cast rays (N,3)+(N,3); returns t (N,), kind index (N,) into KINDS or −1, owner (N,), normals (N,3)."""
        import open3d as o3d

        rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=1)
        out = self.raycasting.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t = out["t_hit"].numpy().astype(float)
        gid = out["geometry_ids"].numpy().astype(np.int64)
        prim = out["primitive_ids"].numpy().astype(np.int64)
        kind = np.full(len(t), -1)
        owner = np.full(len(t), -1)
        for g, k in self.kind_of_geometry.items():
            sel = gid == g
            kind[sel] = self.KINDS.index(k)
            owner[sel] = self.owner[k][prim[sel]]
        return {"t": t, "kind": kind, "owner": owner,
                "normals": out["primitive_normals"].numpy().astype(float)}

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(N,) True where a ray from ``origins`` along ``directions`` hits anything."""
        import open3d as o3d

        if len(origins) == 0:
            return np.zeros(0, bool)
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        return self.raycasting.test_occlusions(o3d.core.Tensor(rays), tnear=0.0).numpy().astype(bool)
