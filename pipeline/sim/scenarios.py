"""Scenarios: scenes, rigs and viewpoints that reproduce the thesis's experiments and go beyond.

``build_scenario(name, seed, **overrides)`` returns a :class:`ScenarioSpec`: a plain record of
the scene, the rig, the true and the reported (possibly perturbed) left-camera poses and the
ground truth.  Everything random comes from ``numpy.random.Generator(seed)``, so a name and a
seed fix the session bit for bit.

World frame: metres, z up; the rig mostly looks along +y.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import CitrusmapError
from ..frames import look_at, make_transform
from ..rig import Camera, StereoRig, thesis_rig
from ..session import GroundTruthFruit, PoseSigma
from .scene import Backdrop, Block, Branch, Fruit, Leaf, Lighting, Scene

SCENARIOS = ("exp1", "exp2", "exp3", "exp4", "canopy", "canopy-mono")
DEFAULT_SEMI_AXES = (0.0445, 0.0375)  # a = b (equatorial), c (polar), metres
DEFAULT_SIZE_SIGMA = 0.0015  # metres
THESIS_POSE_SIGMA = PoseSigma(t=0.003, r=math.radians(0.1))
CANOPY_FRUITS = 32  # fruit of a canopy scenario without option 'n_fruits'


class SimulationError(CitrusmapError):
    """A scenario name, override or output folder the simulator cannot use."""


@dataclass
class ScenarioSpec:
    """What a scenario renders.

    Attributes
    ----------
    name, seed : scenario name and seed.
    scene : the :class:`Scene`.
    rig : the stereo (or mono) rig.
    view_ids : one id per view (``v000`` …).
    true_poses : (4, 4) true world_T_left per view (what is rendered).
    reported_poses : (4, 4) world_T_left per view as the robot reports it (written to
        ``session.yaml``); equal to ``true_poses`` unless ``pose_sigma`` is set.
    pose_sigma : 1-σ of the reported poses, or None (poses exact).
    ground_truth : fruits (or block corners ``c0..c3``, without semi-axes).
    image_format : ``png`` (default, lossless) or ``jpg``.
    overrides : the options the scenario was built with.
    n_fruits_requested : the fruit a canopy scenario was asked for (None for the others).  A
        crowded crown can hold fewer without overlap: ``len(scene.fruits)`` were placed, and
        :attr:`fruit_shortfall` and :func:`shortfall_warning` say how many are missing.
    """

    name: str
    seed: int
    scene: Scene
    rig: StereoRig
    view_ids: list[str]
    true_poses: list[np.ndarray]
    reported_poses: list[np.ndarray]
    pose_sigma: PoseSigma | None
    ground_truth: list[GroundTruthFruit]
    image_format: str = "png"
    overrides: dict = field(default_factory=dict)
    n_fruits_requested: int | None = None

    @property
    def fruit_shortfall(self) -> int:
        """Fruit asked for that found no room without overlap (0: all placed, or not a canopy)."""
        if self.n_fruits_requested is None:
            return 0
        return max(0, self.n_fruits_requested - len(self.scene.fruits))


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------

def scaled_rig(rig: StereoRig, scale: float) -> StereoRig:
    """The rig with images resized by ``scale`` (same optics, fewer pixels), e.g. for quick tests."""
    def cam(c: Camera | None):
        if c is None:
            return None
        K = c.K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[0, 2] = (K[0, 2] + 0.5) * scale - 0.5  # pixel centres stay pixel centres
        K[1, 2] = (K[1, 2] + 0.5) * scale - 0.5
        return Camera(K, c.D.copy(), int(round(c.width * scale)), int(round(c.height * scale)))
    return StereoRig(cam(rig.left), cam(rig.right), rig.R.copy(), rig.T.copy())


def mono_rig(rig: StereoRig) -> StereoRig:
    return StereoRig(rig.left, None)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def _frame_from_z(z, rng) -> np.ndarray:
    """A rotation with z axis ``z`` and a random spin about it."""
    z = np.asarray(z, float) / np.linalg.norm(z)
    a = rng.normal(size=3)
    x = a - (a @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _fruit_color(rng) -> np.ndarray:
    base = np.array([0.78, 0.21, 0.010])  # linear RGB of a ripe orange
    c = base * np.array([rng.uniform(0.88, 1.05), rng.uniform(0.8, 1.2), rng.uniform(0.6, 1.6)])
    if rng.random() < 0.12:  # a little greening on some fruit
        c = c * 0.75 + np.array([0.22, 0.30, 0.02]) * 0.25
    return c


def make_fruit(fruit_id, center, rng, semi_axes=DEFAULT_SEMI_AXES, size_sigma=DEFAULT_SIZE_SIGMA,
               max_tilt_deg=25.0) -> Fruit:
    """A fruit with semi-axes drawn around ``semi_axes`` (a, c) with ``size_sigma``, polar axis
    tilted from vertical by up to ``max_tilt_deg``, and a ripe-orange colour with variation."""
    a = max(0.01, rng.normal(semi_axes[0], size_sigma))
    c = max(0.01, rng.normal(semi_axes[1], size_sigma))
    tilt = math.radians(max_tilt_deg) * math.sqrt(rng.random())
    az = rng.uniform(0, 2 * math.pi)
    axis = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
    return Fruit(fruit_id, np.asarray(center, float), np.array([a, a, c]), _frame_from_z(axis, rng),
                 _fruit_color(rng))


def _leaf_color(rng) -> np.ndarray:
    if rng.random() < 0.015:  # an old yellow-orange leaf: orange-ish not-fruit, sparingly
        return np.array([0.45, 0.24, 0.03]) * rng.uniform(0.8, 1.1)
    return np.array([0.040, 0.100, 0.018]) * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3)


def make_leaf(center, rng, normal_bias=(0.0, -0.5, 0.8), length=None, normal=None) -> Leaf:
    """A leaf 6–10 cm long at ``center`` with a random orientation leaning towards ``normal_bias``."""
    length = rng.uniform(0.06, 0.10) if length is None else length
    width = length * rng.uniform(0.38, 0.55)
    if normal is None:
        normal = rng.normal(size=3) + np.asarray(normal_bias)
    R = _frame_from_z(normal, rng)
    return Leaf(np.asarray(center, float), R, length, width, _leaf_color(rng), fold=rng.uniform(0.05, 0.25))


def _twig(fruit: Fruit, rng) -> Branch:
    top = fruit.center + fruit.rotation[:, 2] * fruit.semi_axes[2] * 0.97
    end = top + np.array([rng.normal(0, 0.02), rng.normal(0, 0.02), rng.uniform(0.05, 0.11)])
    color = np.array([0.10, 0.11, 0.03]) * rng.uniform(0.8, 1.2)
    return Branch(top, end, 0.0025, color)


def _bark(rng):
    return np.array([0.16, 0.10, 0.055]) * rng.uniform(0.7, 1.2)


def perturb_pose(world_T_left: np.ndarray, sigma: PoseSigma, rng) -> np.ndarray:
    """The pose as a robot would report it: translation and rotation (about the world axes)
    off by normal errors of ``sigma.t`` metres and ``sigma.r`` radians per axis."""
    dR, _ = cv2.Rodrigues(rng.normal(0.0, sigma.r, 3))
    return make_transform(dR @ world_T_left[:3, :3], world_T_left[:3, 3] + rng.normal(0.0, sigma.t, 3))


def _visible_margin(rig: StereoRig, world_T_left, point, margin=0.12) -> bool:
    """True if ``point`` projects inside the left image, ``margin`` (share) away from the border."""
    cam_T_world = np.linalg.inv(world_T_left)
    p = cam_T_world[:3, :3] @ point + cam_T_world[:3, 3]
    if p[2] <= 0.1:
        return False
    uv = rig.left.project(p[None])[0]
    w, h = rig.left.width, rig.left.height
    return margin * w < uv[0] < (1 - margin) * w and margin * h < uv[1] < (1 - margin) * h


def _far_trees(y=4.5, z=1.2):
    return Backdrop(np.array([0.0, y, z]), np.array([0.0, -1.0, 0.0]), (40.0, 2.6), "trees")


def _sun(rng, elevation_deg=(45, 70), azimuth_deg=(-150, -30)):
    """Sun direction from the camera side (world −y half), elevation in degrees."""
    el = math.radians(rng.uniform(*elevation_deg))
    az = math.radians(rng.uniform(*azimuth_deg))
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


# ---------------------------------------------------------------------------------------------
# Scenarios
# ---------------------------------------------------------------------------------------------

def _exp1(rng, o):
    """Block at 25 distances 0.30–1.50 m (50 mm steps): the camera backs away from its face."""
    n_views = o.get("n_views", 25)
    face_center = np.array([0.0, 0.0, 1.0])
    R = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # x right, y down, z into block
    block = Block(face_center, R)
    stand = Branch(face_center + [0, 0.015, -0.037], np.array([0.0, 0.015, 0.0]), 0.012,
                   np.array([0.25, 0.25, 0.25]))
    scene = Scene(block=block, branches=(stand,),
                  backdrop=Backdrop(np.array([0.0, 1.2, 1.5]), np.array([0.0, -1.0, 0.0]), (20.0, 3.0), "wall"),
                  ground_z=0.0, lighting=Lighting(sun_direction=_sun(rng, (50, 65)), ambient=0.7))
    # the block sits between the two cameras, so both see it from 0.4 m on (at 0.3 m it is cut)
    offset = np.array([-0.076 + rng.uniform(-0.01, 0.01), 0.0, rng.uniform(-0.015, 0.015)])
    # fewer views (quick tests) pick distances evenly over the whole 0.3-1.5 m range
    steps = np.unique(np.round(np.linspace(0, 24, n_views)).astype(int)) if n_views < 25 else np.arange(25)
    distances = 0.30 + 0.05 * steps
    poses = []
    for d in distances:
        eye = face_center + offset + np.array([0.0, -d, 0.0])
        poses.append(look_at(eye, eye + [0, 1.0, 0]))
    gt = [GroundTruthFruit(f"c{i}", c) for i, c in enumerate(block.corners())]
    return scene, poses, gt, None


def _exp2(rng, o):
    """4 fruits 0.65–1.20 m from the first view; 6 views backing away in 50 mm steps (→ 1.45 m)."""
    n_views = o.get("n_views", 6)
    cam0 = np.array([0.0, 0.0, 1.1])
    depths = np.array([0.65, 0.83, 1.00, 1.20]) + rng.uniform(-0.01, 0.01, 4)
    lateral = np.array([[-0.13, 0.05], [0.11, -0.06], [-0.02, -0.09], [0.17, 0.08]])
    lateral += rng.uniform(-0.015, 0.015, lateral.shape)
    fruits, branches, leaves = [], [], []
    for i, (y, (x, dz)) in enumerate(zip(depths, lateral)):
        f = make_fruit(f"f{i:02d}", cam0 + [x * y / 0.65, y, dz * y / 0.65], rng, o["semi_axes"], o["size_sigma"])
        fruits.append(f)
        tw = _twig(f, rng)
        branches.append(Branch(tw.start, tw.start + [0, 0, 0.5], 0.003, tw.color))  # hung up on a twig
        for _ in range(2):  # leaves beside and behind the twig, not in front of the fruit
            leaves.append(make_leaf(tw.end + rng.normal(0, 0.03, 3) + [0, 0.05, 0.02], rng))
    scene = Scene(tuple(fruits), tuple(leaves), tuple(branches), backdrop=_far_trees(3.5, 1.1), ground_z=0.0,
                  lighting=Lighting(sun_direction=_sun(rng)))
    poses = []
    for i in range(n_views):
        eye = cam0 + [0, -0.05 * i, 0]
        poses.append(look_at(eye, eye + [0, 1.0, 0]))
    return scene, poses, _fruit_gt(fruits), None


def _viewpoints(rng, rig, target, n_views, points, max_az=40.0):
    """Arbitrary robot viewpoints around ``target`` (0.55–0.95 m away) that see every point."""
    poses = []
    while len(poses) < n_views:
        dist = rng.uniform(0.55, 0.95)
        az = math.radians(rng.uniform(-max_az, max_az))
        el = math.radians(rng.uniform(-10, 25))
        eye = target + dist * np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
        pose = look_at(eye, target + rng.normal(0, 0.03, 3))
        if all(_visible_margin(rig, pose, p, 0.15) for p in points):
            poses.append(pose)
    return poses


def _exp3(rng, o, rig):
    """One fruit on a twig among a few leaves, 5 arbitrary robot viewpoints."""
    center = np.array([0.0, 1.0, 1.2])
    f = make_fruit("f00", center, rng, o["semi_axes"], o["size_sigma"])
    tw = _twig(f, rng)
    leaves = [make_leaf(tw.end + rng.normal(0, 0.03, 3) + [0, 0.04, 0.01], rng) for _ in range(4)]
    branch = Branch(tw.end + [0, 0.03, 0], tw.end + [0.4, 0.25, 0.35], 0.01, _bark(rng))
    scene = Scene((f,), tuple(leaves), (tw, branch), backdrop=_far_trees(3.5), ground_z=0.0,
                  lighting=Lighting(sun_direction=_sun(rng)))
    poses = _viewpoints(rng, rig, center, o.get("n_views", 5), [center])
    return scene, poses, _fruit_gt([f]), THESIS_POSE_SIGMA


def _exp4(rng, o, rig):
    """Three fruits partly hidden by leaves in front of them, 5 arbitrary robot viewpoints."""
    target = np.array([0.0, 1.0, 1.2])
    offsets = [np.array([-0.08, 0.0, 0.05]), np.array([0.09, 0.03, 0.04]), np.array([0.0, -0.02, -0.07])]
    fruits, branches, leaves = [], [], []
    for i, off in enumerate(offsets):
        f = make_fruit(f"f{i:02d}", target + off + rng.uniform(-0.01, 0.01, 3), rng, o["semi_axes"], o["size_sigma"])
        fruits.append(f)
        tw = _twig(f, rng)
        branches.append(tw)
        leaves += [make_leaf(tw.end + rng.normal(0, 0.025, 3), rng) for _ in range(3)]
        # one or two leaves just in front of the fruit, covering part of it
        ang0 = rng.uniform(0, 2 * math.pi)
        for k in range(2):
            ang = ang0 + k * math.pi + rng.normal(0, 0.4)  # on opposite sides: the fruit stays half visible
            lateral = np.array([math.cos(ang), 0.0, math.sin(ang)]) * f.semi_axes[0] * rng.uniform(0.55, 0.85)
            c = f.center + lateral + [0, -f.semi_axes[0] - rng.uniform(0.010, 0.025), 0]
            leaves.append(make_leaf(c, rng, length=rng.uniform(0.08, 0.10),
                                    normal=np.array([0, -1.0, 0]) + rng.normal(0, 0.25, 3)))
    branches.append(Branch(target + [-0.3, 0.12, -0.3], target + [0.35, 0.15, 0.4], 0.012, _bark(rng)))
    scene = Scene(tuple(fruits), tuple(leaves), tuple(branches), backdrop=_far_trees(3.5), ground_z=0.0,
                  lighting=Lighting(sun_direction=_sun(rng)))
    poses = _viewpoints(rng, rig, target, o.get("n_views", 5), [f.center for f in fruits], max_az=30.0)
    return scene, poses, _fruit_gt(fruits), THESIS_POSE_SIGMA


def _canopy(rng, o):
    """A leafy canopy wall 0.85–1.3 m from a rig scanning sideways along x.

    Fruits hang in clusters of 1–3 (touching), leaves in front hide parts of them, leaves above
    shade them; fruit at the ends of the scan are seen by one camera only.
    """
    n_views = o.get("n_views", 8)
    n_fruits = o.get("n_fruits", CANOPY_FRUITS)
    h, step = 1.2, 0.10
    xs = (np.arange(n_views) - (n_views - 1) / 2) * step
    grow = max(1.0, (n_fruits / 40) ** (1 / 3))
    x_lo, x_hi = xs[0] - 0.28, xs[-1] + 0.28 + 0.15  # the right camera sees 15 cm further
    y_lo, y_hi = 0.85, 0.85 + 0.45 * grow
    z_half = 0.22 * grow

    sizes = []
    while sum(sizes) < n_fruits:
        sizes.append(int(min(rng.choice([1, 1, 1, 1, 2, 2, 3]), n_fruits - sum(sizes))))
    fruits: list[Fruit] = []

    def free(c, r, ignore=()):
        return all(np.linalg.norm(c - f.center) > r + f.semi_axes.max() + 0.004
                   for f in fruits if f.id not in ignore)

    for size in sizes:  # a cluster that finds no room in 200 tries is left out: see fruit_shortfall
        for _attempt in range(200):
            c0 = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_lo, y_hi), h + rng.uniform(-z_half, z_half)])
            group = [make_fruit(f"f{len(fruits):02d}", c0, rng, o["semi_axes"], o["size_sigma"])]
            ok = free(c0, group[0].semi_axes.max())
            for _k in range(size - 1):
                if not ok:
                    break
                prev = group[rng.integers(len(group))]
                d = rng.normal(size=3) * [1.0, 0.35, 0.8]
                d /= np.linalg.norm(d)
                nf = make_fruit("tmp", c0, rng, o["semi_axes"], o["size_sigma"])
                nf.center = prev.center + d * (prev.semi_axes[0] + nf.semi_axes[0]) * 0.98  # touching
                ok = free(nf.center, nf.semi_axes.max()) and all(
                    np.linalg.norm(nf.center - g.center) > 0.9 * (g.semi_axes[0] + nf.semi_axes[0]) for g in group)
                group.append(nf)
            if ok:
                for g in group:
                    g.id = f"f{len(fruits):02d}"
                    fruits.append(g)
                break
    branches = [_twig(f, rng) for f in fruits]
    centers = np.array([f.center for f in fruits])
    radii = np.array([f.semi_axes.max() for f in fruits])

    def clear_of_fruit(p, margin):
        return np.all(np.linalg.norm(centers - p, axis=1) > radii + margin)

    for _ in range(int(6 + (x_hi - x_lo) * 4)):  # main branches behind the fruit
        for _attempt in range(30):
            a = np.array([rng.uniform(x_lo, x_hi), rng.uniform(y_hi - 0.1, y_hi + 0.25), h - 0.8])
            b = a + [rng.normal(0, 0.35), rng.normal(0, 0.1), 1.6]
            r = rng.uniform(0.01, 0.025)
            s = np.linspace(0, 1, 40)[:, None]
            if all(clear_of_fruit(p, r + 0.005) for p in a + s * (b - a)):
                branches.append(Branch(a, b, r, _bark(rng)))
                break
    leaves = []
    for tw in branches[:len(fruits)]:  # leaf tufts at the fruit's twigs: shade from above, partial cover
        for _ in range(rng.integers(3, 7)):
            c = tw.end + rng.normal(0, 0.035, 3) + [0, -0.01, 0.01]
            if clear_of_fruit(c, 0.012):
                leaves.append(make_leaf(c, rng))
    n_leaves = int(900 * (x_hi - x_lo) / 1.3 * grow)
    for k in range(n_leaves):
        if k < n_leaves // 4:  # a front layer that hides parts of many fruit
            y = rng.uniform(0.66, 0.95)
        else:
            y = 0.68 + (y_hi + 0.35 - 0.68) * math.sqrt(rng.random())  # denser towards the back
        c = np.array([rng.uniform(x_lo - 0.2, x_hi + 0.2), y, h + rng.uniform(-z_half - 0.25, z_half + 0.25)])
        if clear_of_fruit(c, 0.015):
            leaves.append(make_leaf(c, rng))
    scene = Scene(tuple(fruits), tuple(leaves), tuple(branches), backdrop=_far_trees(4.5, h), ground_z=0.0,
                  lighting=Lighting(sun_direction=_sun(rng, (35, 65)), ambient=0.5))
    poses = []
    for x in xs:
        eye = np.array([x, 0.0, h]) + rng.normal(0, 0.005, 3)
        target = eye + [rng.normal(0, 0.02), 1.0, rng.normal(0, 0.02)]
        poses.append(look_at(eye, target))
    sigma = o.get("pose_sigma")
    return scene, poses, _fruit_gt(fruits), sigma


def _fruit_gt(fruits):
    return [GroundTruthFruit(f.id, f.center.copy(), f.semi_axes.copy()) for f in fruits]


ALLOWED_OVERRIDES = {"n_fruits", "n_views", "size_sigma", "semi_axes", "pose_sigma", "scale", "rig",
                     "image_format"}


def build_scenario(name: str, seed: int = 0, **overrides) -> ScenarioSpec:
    """The scene, rig and poses of scenario ``name`` for ``seed``.

    Parameters
    ----------
    name : one of :data:`SCENARIOS`.
    seed : seed of the ``numpy.random.Generator`` that draws everything.
    overrides :
        ``n_fruits`` (canopy), ``n_views`` (all), ``size_sigma`` (m), ``semi_axes`` ((a, c) m),
        ``pose_sigma`` (:class:`PoseSigma` or (t m, r rad); None for exact poses), ``scale``
        (image scale, e.g. 0.5 for 320×240), ``rig`` (a :class:`StereoRig` instead of the
        thesis rig), ``image_format`` (``png`` or ``jpg``).
    """
    if name not in SCENARIOS:
        raise SimulationError(f"unknown scenario '{name}'; choose one of {', '.join(SCENARIOS)}")
    unknown = set(overrides) - ALLOWED_OVERRIDES
    if unknown:
        raise SimulationError(f"unknown scenario option(s) {sorted(unknown)}; allowed: {sorted(ALLOWED_OVERRIDES)}")
    o = {k: v for k, v in overrides.items() if v is not None or k == "pose_sigma"}
    o_passed = dict(o)
    o.setdefault("semi_axes", DEFAULT_SEMI_AXES)
    o.setdefault("size_sigma", DEFAULT_SIZE_SIGMA)
    for key in ("n_views", "n_fruits"):
        if key in o and (int(o[key]) != o[key] or o[key] < 1):
            raise SimulationError(f"option '{key}' must be a positive integer, got {o[key]!r}")
    if "n_views" in o and name == "exp1" and o["n_views"] > 25:
        raise SimulationError(f"exp1 has 25 distances; option 'n_views' = {o['n_views']} is too many")
    fmt = o.get("image_format", "png")
    if fmt not in ("png", "jpg"):
        raise SimulationError(f"option 'image_format' must be 'png' or 'jpg', got {fmt!r}")

    rng = np.random.default_rng(seed)
    rig = o.get("rig") or thesis_rig()
    if "scale" in o and o["scale"] != 1:
        rig = scaled_rig(rig, float(o["scale"]))
    if name == "canopy-mono":
        rig = mono_rig(rig)

    if name == "exp1":
        scene, poses, gt, sigma = _exp1(rng, o)
    elif name == "exp2":
        scene, poses, gt, sigma = _exp2(rng, o)
    elif name == "exp3":
        scene, poses, gt, sigma = _exp3(rng, o, rig)
    elif name == "exp4":
        scene, poses, gt, sigma = _exp4(rng, o, rig)
    else:
        scene, poses, gt, sigma = _canopy(rng, o)
    if "pose_sigma" in overrides:
        sigma = overrides["pose_sigma"]
    if sigma is not None and not isinstance(sigma, PoseSigma):
        sigma = PoseSigma(float(sigma[0]), float(sigma[1]))
    pose_rng = np.random.default_rng([seed, 1])  # separate stream: same scene whatever the sigma
    reported = [perturb_pose(p, sigma, pose_rng) if sigma is not None else p.copy() for p in poses]
    requested = int(o.get("n_fruits", CANOPY_FRUITS)) if name.startswith("canopy") else None
    return ScenarioSpec(name, seed, scene, rig, [f"v{i:03d}" for i in range(len(poses))], poses, reported,
                        sigma, gt, fmt, o_passed, requested)


def shortfall_warning(spec: ScenarioSpec) -> str | None:
    """``'canopy: placed 491 of 500 fruit (no room for 9 more without overlap)'`` when a canopy
    holds fewer fruit than asked for, else None."""
    missing = spec.fruit_shortfall
    if not missing:
        return None
    return (f"{spec.name}: placed {len(spec.scene.fruits)} of {spec.n_fruits_requested} fruit "
            f"(no room for {missing} more without overlap)")


def describe(spec: ScenarioSpec) -> str:
    """One line: what the scenario holds (and, for a crowded canopy, how many fruit found no room)."""
    s = spec.scene
    cams = "stereo" if spec.rig.right is not None else "mono"
    fruits = f"{len(s.fruits)} fruits"
    if spec.fruit_shortfall:
        fruits = (f"{len(s.fruits)} of {spec.n_fruits_requested} fruits "
                  f"(no room for {spec.fruit_shortfall} more without overlap)")
    return (f"{spec.name} seed {spec.seed}: {len(spec.view_ids)} views ({cams}, {spec.rig.left.width}×"
            f"{spec.rig.left.height}), {fruits}, {len(s.leaves)} leaves, {len(s.branches)} branches"
            + (", block" if s.block is not None else ""))


__all__ = ["SCENARIOS", "ScenarioSpec", "SimulationError", "build_scenario", "describe", "shortfall_warning",
           "make_fruit", "make_leaf", "perturb_pose", "scaled_rig", "mono_rig", "THESIS_POSE_SIGMA",
           "CANOPY_FRUITS"]
