"""Render a :class:`~pipeline.sim.scene.Scene` through a stereo rig by Open3D ray casting.

Each raw pixel ``(u, v)`` (integer coordinates = pixel centres, OpenCV's convention) gets the
ray of its ideal point ``cv2.undistortPoints((u, v), K, D)``, so the rendered raw image carries
the calibration's lens distortion exactly: a world point projected with ``cv2.projectPoints``
and the same ``K, D`` lands on the pixel that shows it.

Shading: Lambertian sun with ray-cast shadows, hemispherical sky ambient with a few
ambient-occlusion rays per pixel (so fruit deep in the canopy are darker), Blinn–Phong
highlights (fruit may saturate), procedural textures (peel dimples, leaf veins, bark, soil),
lens vignetting and blur, and sensor noise.  Lighting varies a little per view.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from ..frames import invert_transform
from ..rig import Camera, StereoRig
from .scene import BLOCK, NOT_FRUIT, Scene

FRUIT, LEAF, BRANCH, BLOCK_KIND, GROUND, BACKDROP = range(6)
AO_SAMPLES = 2
AO_RANGE = 0.25  # metres: occluders farther than this don't darken the ambient light


@dataclass
class RenderedView:
    """The images of one view and their id buffers.

    Attributes
    ----------
    left, right : (H, W, 3) uint8 BGR raw (distorted) images; ``right`` None for a mono rig.
    fruit_ids_left, fruit_ids_right : (H, W) int32 id buffers: the index into ``fruit_names``
        of the fruit each pixel shows, ``NOT_FRUIT`` (−1) elsewhere, ``BLOCK`` (−2) on the
        exp1 block.
    fruit_names : ids of ``scene.fruits`` in order (``f00`` …).
    depth_left, depth_right : (H, W) float32 distance along the optical axis (z) in metres,
        inf where the ray hits nothing.
    world_T_left, world_T_right : true camera poses used for rendering.
    """

    left: np.ndarray
    right: np.ndarray | None
    fruit_ids_left: np.ndarray
    fruit_ids_right: np.ndarray | None
    fruit_names: tuple[str, ...]
    depth_left: np.ndarray
    depth_right: np.ndarray | None
    world_T_left: np.ndarray
    world_T_right: np.ndarray | None


# ---------------------------------------------------------------------------------------------
# Rays and noise
# ---------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=8)
def _camera_rays_cached(key):
    K = np.frombuffer(key[0]).reshape(3, 3)
    D = np.frombuffer(key[1])
    w, h = key[2], key[3]
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    uv = np.column_stack([u.ravel(), v.ravel()])
    return pixel_rays(K, D, uv)


def pixel_rays(K: np.ndarray, D: np.ndarray, uv_raw: np.ndarray) -> np.ndarray:
    """Unit rays (N, 3) in the camera frame through raw (distorted) pixels (N, 2)."""
    xy = cv2.undistortPoints(np.asarray(uv_raw, float).reshape(-1, 1, 2), K, D).reshape(-1, 2)
    d = np.column_stack([xy, np.ones(len(xy))])
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def camera_rays(cam: Camera) -> np.ndarray:
    """Unit rays (H·W, 3), row-major, through every raw pixel of ``cam``; cached."""
    key = (np.ascontiguousarray(cam.K, float).tobytes(), np.ascontiguousarray(cam.D, float).tobytes(),
           int(cam.width), int(cam.height))
    return _camera_rays_cached(key)


def _srgb_lut(n=8192):
    x = np.linspace(0.0, 1.0, n)
    return (255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)).astype(np.float32)


_SRGB_LUT = _srgb_lut()  # linear radiance -> sRGB DN; a table is much faster than pow per pixel
_NOISE_GRID = np.random.default_rng(20240611).random((64, 64, 64))


def _noise(points: np.ndarray, scale: float) -> np.ndarray:
    """Smooth value noise in [0, 1] at (N, 3) points (metres), feature size ≈ 1/scale."""
    if len(points) == 0:
        return np.zeros(0)
    c = (points * scale).T
    return ndimage.map_coordinates(_NOISE_GRID, c, order=1, mode="grid-wrap")


# ---------------------------------------------------------------------------------------------
# Shading
# ---------------------------------------------------------------------------------------------

def _view_lighting(scene: Scene, rng: np.random.Generator):
    lt = scene.lighting
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(lt.jitter_deg) * rng.normal()
    R, _ = cv2.Rodrigues(axis * angle)
    sun = R @ lt.sun_direction
    sun /= np.linalg.norm(sun)
    sun_int = lt.sun_intensity * max(0.2, 1 + lt.jitter_intensity * rng.normal())
    exposure = lt.exposure * max(0.5, 1 + 0.5 * lt.jitter_intensity * rng.normal())
    return sun, sun_int, exposure


def _fruit_surface(scene, owner, p):
    centers = np.array([f.center for f in scene.fruits])[owner]
    rots = np.array([f.rotation for f in scene.fruits])[owner]
    axes = np.array([f.semi_axes for f in scene.fruits])[owner]
    local = np.einsum("nji,nj->ni", rots, p - centers)  # R^T (p - c)
    n = np.einsum("nij,nj->ni", rots, local / axes ** 2)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    albedo = np.array([f.color for f in scene.fruits])[owner].copy()
    dimples = _noise(local, 450.0) * 0.6 + _noise(local, 90.0) * 0.4
    albedo *= (0.86 + 0.28 * dimples)[:, None]
    # stem scar: a small dull greenish-brown disc at the +z pole
    pole = local[:, 2] / axes[:, 2]
    scar = np.clip((pole - 0.955) / 0.03, 0, 1)[:, None]
    albedo = albedo * (1 - scar) + np.array([0.10, 0.10, 0.02]) * scar
    spec = (0.35 + 0.3 * dimples) * (1 - scar[:, 0])
    return n, albedo, spec, 30.0


def _leaf_surface(scene, owner, p, normals, d):
    centers = np.array([lf.center for lf in scene.leaves])[owner]
    rots = np.array([lf.rotation for lf in scene.leaves])[owner]
    size = np.array([[lf.length, lf.width] for lf in scene.leaves])[owner]
    local = np.einsum("nji,nj->ni", rots, p - centers)
    facing = np.where((np.sum(normals * d, axis=1) > 0)[:, None], -normals, normals)
    upper = np.sum(facing * rots[:, :, 2], axis=1) > 0
    albedo = np.array([lf.color for lf in scene.leaves])[owner].copy()
    albedo[~upper] = albedo[~upper] * 1.5 + np.array([0.02, 0.03, 0.0])
    x = local[:, 0] / size[:, 0]
    y = np.abs(local[:, 1] / size[:, 1])
    midrib = np.clip(1 - y / 0.035, 0, 1)
    veins = np.clip(np.cos(2 * np.pi * (x * 8 + y * 3.0)) * 3 - 2.2, 0, 1) * (y < 0.42)
    albedo *= (1 + 0.45 * midrib + 0.18 * veins)[:, None]
    albedo *= (0.8 + 0.4 * _noise(p, 60.0))[:, None]
    spec = np.where(upper, 0.22, 0.03)
    return facing, albedo, spec, 45.0


def _branch_surface(scene, owner, p):
    starts = np.array([b.start for b in scene.branches])[owner]
    ends = np.array([b.end for b in scene.branches])[owner]
    u = ends - starts
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = p - starts
    n = q - np.sum(q * u, axis=1, keepdims=True) * u
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    albedo = np.array([b.color for b in scene.branches])[owner]
    albedo = albedo * (0.6 + 0.8 * _noise(p, 150.0))[:, None]
    return n, albedo, np.full(len(p), 0.02), 10.0


def _sky(d, lt):
    up = np.clip(d[:, 2] * 2.5 + 0.1, 0, 1)[:, None]
    horizon = np.array([0.92, 0.95, 1.0]) * 1.15
    zenith = lt.sky_color * 0.95
    return horizon * (1 - up) + zenith * up


def render_camera(scene: Scene, cam: Camera, world_T_cam: np.ndarray, sun: np.ndarray,
                  sun_int: float, exposure: float, rng: np.random.Generator,
                  gain=(1.0, 1.0, 1.0)):
    """Render one camera: (image (H,W,3) uint8 BGR, id buffer (H,W) int32, depth (H,W) float32)."""
    rc = scene.raycaster()
    lt = scene.lighting
    H, W = cam.height, cam.width
    d_cam = camera_rays(cam)
    R = world_T_cam[:3, :3]
    d = d_cam @ R.T
    o = world_T_cam[:3, 3]
    hit = rc.cast(o[None, :], d)
    t, kind, owner = hit["t"], hit["kind"], hit["owner"]
    ok = np.isfinite(t) & (kind >= 0)
    p = o + d * np.where(ok, t, 0.0)[:, None]

    n = np.zeros_like(d)
    albedo = np.zeros_like(d)
    spec = np.zeros(len(d))
    shin = np.ones(len(d))
    for k in range(6):
        sel = np.flatnonzero(ok & (kind == k))
        if len(sel) == 0:
            continue
        ps = p[sel]
        if k == FRUIT:
            nk, ak, sk, hk = _fruit_surface(scene, owner[sel], ps)
        elif k == LEAF:
            nk, ak, sk, hk = _leaf_surface(scene, owner[sel], ps, hit["normals"][sel], d[sel])
        elif k == BRANCH:
            nk, ak, sk, hk = _branch_surface(scene, owner[sel], ps)
        elif k == BLOCK_KIND:
            nk = hit["normals"][sel]
            nk = np.where((np.sum(nk * d[sel], axis=1) > 0)[:, None], -nk, nk)
            ak = scene.block.color * (0.97 + 0.06 * _noise(ps, 300.0))[:, None]
            sk, hk = np.full(len(sel), 0.08), 20.0
        elif k == GROUND:
            nk = np.tile([0.0, 0.0, 1.0], (len(sel), 1))
            mix = _noise(ps, 1.5)[:, None]
            soil = np.array([0.22, 0.15, 0.09]) * (0.7 + 0.6 * _noise(ps, 25.0))[:, None]
            grass = np.array([0.16, 0.20, 0.06]) * (0.6 + 0.8 * _noise(ps, 40.0))[:, None]
            ak = soil * (1 - mix) + grass * mix
            sk, hk = np.zeros(len(sel)), 1.0
        else:
            bd = scene.backdrop
            nk = np.tile(bd.normal / np.linalg.norm(bd.normal), (len(sel), 1))
            if bd.kind == "trees":
                blobs = _noise(ps, 4.0) * 0.6 + _noise(ps, 18.0) * 0.4
                ak = np.array([0.035, 0.075, 0.02]) * (0.3 + 1.6 * blobs)[:, None]
            else:
                ak = np.array([0.55, 0.52, 0.47]) * (0.95 + 0.1 * _noise(ps, 8.0))[:, None]
            sk, hk = np.zeros(len(sel)), 1.0
        n[sel], albedo[sel], spec[sel], shin[sel] = nk, ak, sk, hk

    # Sun: shadow rays from every lit surface point (offset off the surface to avoid self-hits).
    ndotl = n @ sun
    far = ok & (kind == BACKDROP) & (scene.backdrop is not None and scene.backdrop.kind == "trees")
    need = np.flatnonzero(ok & ~far & ((ndotl > 0) | (kind == LEAF)))
    lit = np.zeros(len(d))
    lit[far] = 1.0
    if len(need):
        origin = p[need] + n[need] * 1e-4 + sun * 1e-3
        lit[need] = ~rc.occluded(origin, np.tile(sun, (len(need), 1)))

    # Sky ambient with short ambient-occlusion rays (cosine-weighted about the normal).
    ao = np.ones(len(d))
    near = np.flatnonzero(ok & ~far & (kind != GROUND))
    if len(near):
        blocked = np.zeros(len(near))
        for _ in range(AO_SAMPLES):
            r = rng.normal(size=(len(near), 3))
            r /= np.linalg.norm(r, axis=1, keepdims=True)
            r = n[near] + r
            r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-9)
            rays = np.concatenate([p[near] + n[near] * 1e-4, r], axis=1).astype(np.float32)
            import open3d as o3d
            blocked += rc.raycasting.test_occlusions(o3d.core.Tensor(rays), tnear=1e-4,
                                                     tfar=AO_RANGE).numpy()
        ao_img = np.ones(H * W)
        ao_img[near] = 1 - blocked / AO_SAMPLES
        ao_img = cv2.GaussianBlur(ao_img.reshape(H, W).astype(np.float32), (0, 0), 1.2).ravel()
        ao[near] = 0.15 + 0.85 * ao_img[near]

    sky_tint = 0.55 + 0.45 * lt.sky_color
    ambient = lt.ambient * ao * (0.65 + 0.35 * np.clip(n[:, 2], -1, 1))
    diffuse = sun_int * np.clip(ndotl, 0, None) * lit
    # Leaves lit from behind glow yellow-green through the blade.
    translucent = np.where((kind == LEAF) & (ndotl < 0), -ndotl * lit * sun_int * 0.3, 0.0)
    half = sun - d
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    highlight = spec * np.clip(np.sum(n * half, axis=1), 0, None) ** shin * lit * sun_int * (ndotl > 0)
    radiance = (albedo * (ambient[:, None] * sky_tint + diffuse[:, None] * lt.sun_color)
                + albedo * translucent[:, None] * np.array([1.3, 1.5, 0.5])
                + highlight[:, None] * lt.sun_color)
    radiance[~ok] = _sky(d[~ok], lt)

    img = radiance.reshape(H, W, 3) * exposure * np.asarray(gain)
    # Lens vignetting (cos^4 fall-off of the ray angle, softened).
    cos_theta = d_cam[:, 2].reshape(H, W)
    img *= (0.55 + 0.45 * cos_theta ** 4)[:, :, None]
    dn = _SRGB_LUT[(np.clip(img, 0.0, 1.0) * (len(_SRGB_LUT) - 1) + 0.5).astype(np.int32)]
    dn = cv2.GaussianBlur(dn, (0, 0), 0.6)  # optics: a little blur, anti-aliases edges
    sigma = np.sqrt(1.2 ** 2 + 0.06 * dn)  # read noise + shot noise, DN
    dn = dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    bgr = np.clip(np.rint(dn), 0, 255).astype(np.uint8)[:, :, ::-1].copy()

    ids = np.full(H * W, NOT_FRUIT, np.int32)
    fr = ok & (kind == FRUIT)
    ids[fr] = owner[fr]
    ids[ok & (kind == BLOCK_KIND)] = BLOCK
    depth = np.where(ok, t * d_cam[:, 2], np.inf).astype(np.float32)
    return bgr, ids.reshape(H, W), depth.reshape(H, W)


def render_view(scene: Scene, rig: StereoRig, world_T_left: np.ndarray, rng_or_seed=0) -> RenderedView:
    """Render the left (and right, if the rig has one) image of the rig at ``world_T_left``.

    Parameters
    ----------
    scene : what to draw (its ray-casting scene is built on first use and cached).
    rig : cameras and ``X_right = R·X_left + T``.
    world_T_left : (4, 4) *true* pose of the left camera (OpenCV optical frame) in the world.
    rng_or_seed : ``numpy.random.Generator`` or seed for lighting variation and sensor noise.
    """
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else np.random.default_rng(rng_or_seed)
    world_T_left = np.asarray(world_T_left, float)
    sun, sun_int, exposure = _view_lighting(scene, rng)
    left, ids_l, depth_l = render_camera(scene, rig.left, world_T_left, sun, sun_int, exposure, rng)
    right = ids_r = depth_r = world_T_right = None
    if rig.right is not None:
        world_T_right = world_T_left @ rig.left_T_right
        # the two sensors differ a little in colour gain, as real ones do
        right, ids_r, depth_r = render_camera(scene, rig.right, world_T_right, sun, sun_int, exposure, rng,
                                              gain=(0.97, 1.0, 1.03))
    return RenderedView(left, right, ids_l, ids_r, tuple(f.id for f in scene.fruits),
                        depth_l, depth_r, world_T_left, world_T_right)


# ---------------------------------------------------------------------------------------------
# Ground-truth visibility
# ---------------------------------------------------------------------------------------------

def fruit_visibility(scene: Scene, cam: Camera, world_T_cam: np.ndarray, ids: np.ndarray) -> list[dict]:
    """Per fruit in view: visible pixels (from the id buffer) and pixels of the fruit alone.

    ``full_px`` counts the pixels whose rays hit the fruit's exact ellipsoid when nothing else
    is in the scene, on a sensor extended by a quarter of the image on each side, so a fruit cut
    by the image border has a visible fraction below 1.  ``u, v`` is the projection of the
    centre in raw pixels (NaN behind the camera).  Fruits with no pixel in the image are left out.

    Returns dicts with keys fruit, visible_px, full_px, visible_fraction, u, v.
    """
    cam_T_world = invert_transform(world_T_cam)
    H, W = cam.height, cam.width
    counts = np.bincount(ids[ids >= 0].ravel(), minlength=len(scene.fruits))
    sphere = _unit_sphere_points()
    rows = []
    for i, f in enumerate(scene.fruits):
        c_cam = cam_T_world[:3, :3] @ f.center + cam_T_world[:3, 3]
        r = float(f.semi_axes.max())
        if c_cam[2] <= r * 1.05:
            continue  # behind or straddling the camera: not a usable view of this fruit
        surf = (sphere * f.semi_axes) @ f.rotation.T + f.center
        s_cam = surf @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        uv = cam.project(s_cam)
        lo = np.floor(uv.min(axis=0)) - 2
        hi = np.ceil(uv.max(axis=0)) + 2
        lo = np.maximum(lo, [-W // 4, -H // 4]).astype(int)
        hi = np.minimum(hi, [W - 1 + W // 4, H - 1 + H // 4]).astype(int)
        if np.any(hi < lo) or hi[0] < 0 or hi[1] < 0 or lo[0] > W - 1 or lo[1] > H - 1:
            continue
        u, v = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        uv_box = np.column_stack([u.ravel(), v.ravel()]).astype(float)
        d_cam = pixel_rays(cam.K, cam.D, uv_box)
        # ray-ellipsoid intersection in the fruit's scaled frame: |o' + t d'|^2 = 1
        Rw = cam_T_world[:3, :3].T  # world_R_cam
        o_f = (f.rotation.T @ (world_T_cam[:3, 3] - f.center)) / f.semi_axes
        d_f = (d_cam @ Rw.T @ f.rotation) / f.semi_axes
        a = np.sum(d_f ** 2, axis=1)
        b = 2 * d_f @ o_f
        cc = o_f @ o_f - 1
        inside = b * b - 4 * a * cc > 0
        inside &= (-b) > 0  # intersection in front of the camera
        in_img = (uv_box[:, 0] >= 0) & (uv_box[:, 0] <= W - 1) & (uv_box[:, 1] >= 0) & (uv_box[:, 1] <= H - 1)
        if not np.any(inside & in_img):
            continue
        full = int(inside.sum())
        vis = int(counts[i])
        centre_uv = cam.project(c_cam[None, :])[0]
        rows.append({"fruit": f.id, "visible_px": vis, "full_px": full,
                     "visible_fraction": min(1.0, vis / full) if full else 0.0,
                     "u": float(centre_uv[0]), "v": float(centre_uv[1])})
    return rows


@functools.lru_cache(maxsize=1)
def _unit_sphere_points():
    th, ph = np.meshgrid(np.linspace(0, np.pi, 25), np.linspace(0, 2 * np.pi, 49))
    return np.column_stack([(np.sin(th) * np.cos(ph)).ravel(), (np.sin(th) * np.sin(ph)).ravel(),
                            np.cos(th).ravel()])
