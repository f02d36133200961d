"""How well ``citrusmap calibrate-hand-eye`` finds a simulated mounting, and whether its σ is honest.

Usage::

    .venv/bin/python scripts/eval_hand_eye.py [--seeds 1-10] [--stations 15] [--flange-noise 0.0005,0.05]

For each seed: simulates a capture (:func:`pipeline.sim.board.simulate_hand_eye_capture`, the
thesis's left camera, a 9×6 board of 30 mm squares, flange poses reported with Gaussian noise
of the given metres and degrees per axis), calibrates it as the command does, and compares
``tool_T_left`` with the truth: the translation and rotation error, the closed forms' errors, and
the share of the six per-axis errors within 3 reported σ.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.frames import invert_transform  # noqa: E402
from pipeline.hand_eye import calibrate_hand_eye  # noqa: E402
from pipeline.poses_io import read_poses_csv  # noqa: E402
from pipeline.rig import load_calibration, thesis_rig  # noqa: E402
from pipeline.sim.board import simulate_hand_eye_capture  # noqa: E402


def errors(truth: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(6,) rotation (rad, about the camera's axes) and translation (m) of ``truth⁻¹ · found``."""
    E = invert_transform(truth) @ found
    return np.concatenate([cv2.Rodrigues(E[:3, :3])[0].ravel(), E[:3, 3]])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1-10", help="first-last")
    ap.add_argument("--stations", type=int, default=15)
    ap.add_argument("--flange-noise", default="0.0005,0.05", help="metres,degrees per axis")
    ap.add_argument("--assumed", default=None, metavar="M,DEG",
                    help="the flange σ the calibration is told (default: the simulated noise)")
    args = ap.parse_args(argv)
    first, last = (int(x) for x in args.seeds.split("-"))
    noise_t, noise_deg = (float(x) for x in args.flange_noise.split(","))
    told_t, told_deg = (float(x) for x in (args.assumed or args.flange_noise).split(","))
    told = (max(told_t, 1e-6), np.radians(max(told_deg, 1e-4)))
    rows, z_all, closed_rows = [], [], {}
    print(f"{args.stations} stations, flange noise {1e3 * noise_t:g} mm / {noise_deg:g}° per axis, "
          f"calibration told {1e3 * told[0]:g} mm / {np.degrees(told[1]):g}°")
    print("seed  method      rms px  error mm  error °   σ mm (x y z)        σ ° (x y z)          closed forms' error mm / °")
    for seed in range(first, last + 1):
        with tempfile.TemporaryDirectory() as tmp:
            cap = simulate_hand_eye_capture(tmp, thesis_rig(), n_stations=args.stations, seed=seed,
                                            flange_sigma=(noise_t, np.radians(noise_deg)))
            camera = load_calibration(cap.calibration).left
            poses = read_poses_csv(cap.poses_csv)
            res = calibrate_hand_eye(cap.images, poses, camera, (9, 6), 0.03, flange_sigma=told)
            closed = {}
            for m in res.closed_form_rms_px:
                r = calibrate_hand_eye(cap.images, poses, camera, (9, 6), 0.03, method=m, refine=False)
                ce = errors(cap.tool_T_left, r.tool_T_left)
                closed[m] = (1e3 * np.linalg.norm(ce[3:]), np.degrees(np.linalg.norm(ce[:3])))
                closed_rows.setdefault(m, []).append(closed[m])
        e = errors(cap.tool_T_left, res.tool_T_left)
        s = np.concatenate([res.sigma_r, res.sigma_t])
        z_all.append(np.abs(e / s))
        t_mm, r_deg = 1e3 * np.linalg.norm(e[3:]), np.degrees(np.linalg.norm(e[:3]))
        rows.append((t_mm, r_deg))
        print(f"{seed:4d}  {res.method:10s} {res.rms_px:6.3f}  {t_mm:8.2f}  {r_deg:7.3f}   "
              f"{' '.join(f'{1e3 * x:5.2f}' for x in res.sigma_t)}   {' '.join(f'{np.degrees(x):5.3f}' for x in res.sigma_r)}"
              f"   {' '.join(f'{k} {v[0]:.2f}/{v[1]:.3f}' for k, v in closed.items())}")
    rows = np.array(rows)
    z = np.concatenate(z_all)
    print(f"median error {np.median(rows[:, 0]):.2f} mm / {np.median(rows[:, 1]):.3f}°, max {rows[:, 0].max():.2f} mm "
          f"/ {rows[:, 1].max():.3f}°; per-axis errors within 1σ {np.mean(z <= 1):.3f}, 2σ {np.mean(z <= 2):.3f}, "
          f"3σ {np.mean(z <= 3):.3f} (of {z.size})")
    for m, v in closed_rows.items():
        v = np.array(v)
        print(f"closed form {m:10s} (not refined): median error {np.median(v[:, 0]):.2f} mm / {np.median(v[:, 1]):.3f}°, "
              f"max {v[:, 0].max():.2f} mm / {v[:, 1].max():.3f}°")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
