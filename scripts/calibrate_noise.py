"""Calibrate the per-view pixel noise model (pipeline.estimate.NoiseModel) on simulated views.

For every detection of every simulated view (left and right images) paired with a true fruit,
the pixel measurements the estimators use are compared with their exact values:

* centre: the silhouette-cone axis projected to the image (what both estimators use as the
  fruit centre's pixel) vs the true fruit centre's projection, (du, dv) ideal pixels;
* size: the cone's major half-angle vs the true fruit silhouette's, as f·Δα pixels (what the
  statistical range uses);
* stereo: rectified (u_left, u_right, v) of each matched pair vs the true centre's rectified
  projections.

Each error is recorded with what the detector reports (visible_fraction, fit_residual,
semi-major axis, quality). ``fit`` then fits

    σ = √(base² + (residual_gain·res)²) + occlusion_gain · semi_major · (1 − visible)^power
        · (max(res, 0.25)/0.5)^residual_power          (res = fit_residual, pixels)

by quantile regression (pinball loss at τ = 0.683 on |error| per axis, i.e. σ is the
conditional 68th percentile), separately for the centre and the size, on training seeds, and
prints per-bin 1σ/2σ/3σ shares on held-out seeds. Not part of the product (reads ground truth).

    python scripts/calibrate_noise.py collect --out /tmp/noise.npz
    python scripts/calibrate_noise.py fit /tmp/noise.npz [--shipped]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perception_eval import (assign_dets, detector_model, invert_transform, read_true_poses,  # noqa: E402
                             read_visibility, session_dir, transform_points)

TRAIN = {"exp2": [1, 2, 3, 4], "exp3": [1], "exp4": [1, 2, 3], "canopy": [1, 2]}
TEST = {"exp2": [5, 6, 7, 8], "exp3": [2, 3], "exp4": [4, 5], "canopy": [3, 4]}
# columns of the detection table
SCENARIOS = ["exp2", "exp3", "exp4", "canopy"]
DCOLS = ["split", "cam", "vis", "res", "major", "quality", "true_vis", "du", "dv", "dalpha_px", "dmajor_px", "scenario", "seed"]
SCOLS = ["split", "vis_l", "vis_r", "res_l", "res_r", "major_l", "major_r", "dul", "dur", "dv", "z", "scenario", "seed"]


def collect(sessions: dict[str, list[int]], split: int, model):
    from pipeline.estimate import (detection_cone, project_ideal, rays_to_rectified, rectified_rig,
                                   silhouette_cone)
    from pipeline.perceive import PerceptionConfig, perceive_view
    from pipeline.session import load_session
    from pipeline.silhouette import silhouette_ellipse
    from pipeline.sim import scenario_of_session

    det_rows, st_rows = [], []
    for name, seeds in sessions.items():
        for seed in seeds:
            root = session_dir(name, seed)
            session = load_session(root)
            rig = session.rig
            rect = rectified_rig(rig)
            fruits = {f.id: f for f in scenario_of_session(root).scene.fruits}
            poses = read_true_poses(root)
            vis = read_visibility(root)
            for view in session.views:
                res = perceive_view(view, rig, model, PerceptionConfig(method="stereo"))
                left_T_world = invert_transform(poses[view.id])
                tl = {k: transform_points(left_T_world, f.center) for k, f in fruits.items()}
                tr = {k: rig.R @ c + rig.T for k, c in tl.items()}
                Rl = left_T_world[:3, :3]
                rot = {"left": {k: Rl @ f.rotation for k, f in fruits.items()},
                       "right": {k: rig.R @ Rl @ f.rotation for k, f in fruits.items()}}
                pairs = {}
                for cam_name, dets, truth, camera in (("left", res.left_detections, tl, rig.left),
                                                      ("right", res.right_detections, tr, rig.right)):
                    pairs[cam_name] = assign_dets(dets, truth, camera)
                    f = 0.5 * (camera.fx + camera.fy)
                    for i, fid in pairs[cam_name].items():
                        d = dets[i]
                        try:
                            cone = detection_cone(d, camera)
                            c, ax, ang = silhouette_ellipse(camera.K, truth[fid], fruits[fid].semi_axes, rot[cam_name][fid])
                            true_cone = silhouette_cone(c, ax, ang, camera.K)
                        except (ValueError, np.linalg.LinAlgError):
                            continue
                        e = project_ideal(camera, cone.axis) - project_ideal(camera, truth[fid])
                        dalpha = (cone.half_angles[0] - true_cone.half_angles[0]) * f
                        det_rows.append([split, 0 if cam_name == "left" else 1, d.visible_fraction, d.fit_residual,
                                         d.semi_axes[0], d.quality, vis.get((view.id, cam_name, fid), np.nan),
                                         e[0], e[1], dalpha, d.semi_axes[0] - ax[0], SCENARIOS.index(name), seed])
                for o in res.observations:
                    j = next((j for i, j in res.matches if i == o.det_id), None)
                    fid = pairs["left"].get(o.det_id)
                    if fid is None or j is None or pairs["right"].get(j) != fid:
                        continue  # a wrong match is the matcher's error, not pixel noise
                    ul = rays_to_rectified(tl[fid], rect.R1, rect.P1)[0]
                    ur = rays_to_rectified(tr[fid], rect.R2, rect.P2)[0]
                    sp = o.stereo_px
                    st_rows.append([split, o.left.visible_fraction, o.right.visible_fraction, o.left.fit_residual,
                                    o.right.fit_residual, o.left.semi_axes[0], o.right.semi_axes[0],
                                    sp[0] - ul[0], sp[1] - ur[0], sp[2] - 0.5 * (ul[1] + ur[1]), tl[fid][2],
                                    SCENARIOS.index(name), seed])
            print(f"{name} seed {seed}: {len(det_rows)} detections, {len(st_rows)} stereo pairs so far", flush=True)
    return np.array(det_rows), np.array(st_rows)


# --------------------------------------------------------------------------- fitting
RES_REF_PX = 0.5  # fit residual the occlusion term is scaled to


def sigma_model(theta, vis, res, major):
    """NoiseModel's σ (pixels) for parameters θ = (base, residual_gain, occlusion_gain, power, residual_power)."""
    base, kres, kocc, power, qres = theta
    return np.sqrt(base ** 2 + (kres * res) ** 2) \
        + kocc * major * np.clip(1 - vis, 0, 1) ** power * (np.maximum(res, 0.25) / RES_REF_PX) ** qres


def fit_quantile(abs_err, vis, res, major, tau=0.683, x0=(0.05, 0.3, 0.5, 1.0, 1.0)):
    """θ = (base, residual_gain, occlusion_gain, power, residual_power) minimising the pinball loss at
    ``tau`` (base is held at the NoiseModel's floor, 0.05 px)."""
    def full(t):
        t = np.abs(np.asarray(t, float))
        return np.array([0.05, t[0], t[1], np.clip(t[2], 0.5, 3.0), min(t[3], 3.0)])

    def loss(t):
        r = abs_err - sigma_model(full(t), vis, res, major)
        return np.mean(np.maximum(tau * r, (tau - 1) * r))
    best = None
    for p0 in (1.0, 1.5, 2.5):
        x = np.array(x0[1:], float)
        x[2] = p0
        r = minimize(loss, x, method="Nelder-Mead", options={"xatol": 1e-5, "fatol": 1e-8, "maxiter": 8000})
        if best is None or r.fun < best.fun:
            best = r
    return full(best.x)


def shares(z):
    z = np.abs(z)
    return [float(np.mean(z <= k)) for k in (1, 2, 3)]


def report(title, abs_err, sig, vis):
    print(f"  {title}: n={len(abs_err)}  within 1/2/3σ: " + " / ".join(f"{100 * s:.1f}%" for s in shares(abs_err / sig)))
    for lo, hi in ((0.9, 1.01), (0.8, 0.9), (0.7, 0.8), (0.6, 0.7), (0.5, 0.6), (0.0, 0.5)):
        m = (vis >= lo) & (vis < hi)
        if m.sum() < 5:
            continue
        e, s = abs_err[m], sig[m]
        print(f"    vis {lo:.1f}–{min(hi, 1):.1f}: n {m.sum():4d}  |e| P50 {np.median(e):.2f} P68 {np.quantile(e, .68):.2f} "
              f"P95 {np.quantile(e, .95):.2f} px; σ median {np.median(s):.2f}; within 1/3σ "
              f"{100 * np.mean(e <= s):.0f} / {100 * np.mean(e <= 3 * s):.0f}%")


def shipped_theta():
    """(centre θ, size θ) of the NoiseModel defaults, in sigma_model's parameter order."""
    from pipeline.estimate import NoiseModel
    n = NoiseModel()
    return (np.array([n.base_px, n.residual_gain, n.occlusion_gain, n.occlusion_power, n.residual_power]),
            np.array([n.axis_base_px, n.axis_residual_gain, n.axis_occlusion_gain, n.axis_occlusion_power,
                      n.axis_residual_power]))


def fit(path: Path, tau: float, shipped: bool = False):
    z = np.load(path)
    D, S = z["det"], z["stereo"]
    tr, te = D[:, 0] == 0, D[:, 0] == 1
    vis, res, major = D[:, 2], D[:, 3], D[:, 4]
    # centre: both image axes as samples of one σ
    cen = np.concatenate([np.abs(D[:, 7]), np.abs(D[:, 8])])
    cvis, cres, cmaj = (np.concatenate([x, x]) for x in (vis, res, major))
    ctr = np.concatenate([tr, tr])
    th_c = fit_quantile(cen[ctr], cvis[ctr], cres[ctr], cmaj[ctr], tau)
    th_a = fit_quantile(np.abs(D[tr, 9]), vis[tr], res[tr], major[tr], tau)
    if shipped:
        print("fitted:", np.round(th_c, 3), np.round(th_a, 3), "; the shares below are the shipped NoiseModel's")
        th_c, th_a = shipped_theta()
    for name, t in (("centre", th_c), ("size (f·Δα)", th_a)):
        print(f"{name} σ: base {t[0]:.3f} px, residual_gain {t[1]:.3f}, occlusion_gain {t[2]:.4f}, "
              f"power {t[3]:.2f}, residual_power {t[4]:.2f}")
    cte = np.concatenate([te, te])
    for split_name, m, cm in (("train", tr, ctr), ("held-out", te, cte)):
        print(f"-- {split_name} seeds")
        report("centre (du, dv)", cen[cm], sigma_model(th_c, cvis[cm], cres[cm], cmaj[cm]), cvis[cm])
        report("size f·Δα", np.abs(D[m, 9]), sigma_model(th_a, vis[m], res[m], major[m]), vis[m])
        for k, scen in enumerate(SCENARIOS):
            mk = m & (D[:, 11] == k)
            if mk.any():
                c = np.abs(D[mk, 7:9]) / sigma_model(th_c, vis[mk], res[mk], major[mk])[:, None]
                a = np.abs(D[mk, 9]) / sigma_model(th_a, vis[mk], res[mk], major[mk])
                print(f"    {scen:7s} n {mk.sum():4d}: centre within 1/3σ {100 * np.mean(c <= 1):.0f} / "
                      f"{100 * np.mean(c <= 3):.0f} %, size {100 * np.mean(a <= 1):.0f} / {100 * np.mean(a <= 3):.0f} %")
    # stereo (held-out): u_left, u_right, disparity and row against the model's σ
    if len(S):
        m = S[:, 0] == 1
        sl = sigma_model(th_c, S[m, 1], S[m, 3], S[m, 5])
        sr = sigma_model(th_c, S[m, 2], S[m, 4], S[m, 6])
        print("-- held-out stereo pairs (rectified px)")
        report("u_left", np.abs(S[m, 7]), sl, S[m, 1])
        report("u_right", np.abs(S[m, 8]), sr, S[m, 2])
        report("disparity", np.abs(S[m, 7] - S[m, 8]), np.sqrt(sl ** 2 + sr ** 2), np.minimum(S[m, 1], S[m, 2]))
        report("row (no rectification error in the sim)", np.abs(S[m, 9]), np.sqrt(0.25 * (sl ** 2 + sr ** 2)),
               np.minimum(S[m, 1], S[m, 2]))
        c = np.corrcoef(S[m, 7], S[m, 8])[0, 1]
        print(f"  correlation of u_left and u_right errors: {c:.2f}")
    return th_c, th_a


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--quick", action="store_true", help="one seed each")
    f = sub.add_parser("fit")
    f.add_argument("data", type=Path)
    f.add_argument("--tau", type=float, default=0.683)
    f.add_argument("--shipped", action="store_true", help="report the shares of the NoiseModel defaults")
    args = ap.parse_args(argv)
    if args.cmd == "collect":
        import cv2
        cv2.setRNGSeed(0)
        model, src = detector_model()
        print(f"detector model: {src}")
        train = {k: v[:1] for k, v in TRAIN.items()} if args.quick else TRAIN
        test = {k: v[:1] for k, v in TEST.items()} if args.quick else TEST
        d0, s0 = collect(train, 0, model)
        d1, s1 = collect(test, 1, model)
        np.savez(args.out, det=np.vstack([d0, d1]), stereo=np.vstack([s0, s1]), dcols=DCOLS, scols=SCOLS)
        print(f"wrote {args.out}")
        return 0
    fit(args.data, args.tau, args.shipped)
    return 0


if __name__ == "__main__":
    sys.exit(main())
