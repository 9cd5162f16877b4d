"""Benchmark: calibrating the rig from synthetic board videos, against the true rig.

Writes the ``calibration`` scenario (the ``standard`` rig of the seed; 3 cameras x 120
frames of a 7x5 ChArUco board, mp4), calibrates it as ``heart-tracker calibrate`` does, and
measures:

- ``volume_rms_mm``: a 30 x 30 x 10 mm grid (2 mm spacing) at the rig's focus, projected
  through the TRUE cameras (distortion included), triangulated with the calibrated rig and
  aligned rigidly (rotation and translation, no scale) to the truth: RMS distance (goal
  <= 0.02 mm);
- per camera the reprojection RMS (goal <= 0.3 px) and the focal length error (goal within
  0.5 %);
- ``calibration_s``: detection plus calibration, wall time (goal <= 60 s);
- the same figures for plain OpenCV on the same detections: ``cv2.calibrateCamera`` per
  camera, then ``cv2.stereoCalibrate`` of each camera to camera 0 (intrinsics fixed);
- with ``--tracking``: the ``standard`` recording of the same seed (same rig) tracked with
  an 80-frame total occlusion (100:180), once with its true rig and once with the
  calibrated one (placed in the recording's world by the working volume's rigid alignment:
  the calibration's world is its first camera, the ground truth is in the synthetic world;
  the true first camera's pose would not do, as the calibrated first camera's rotation
  absorbs its principal point's offset, 0.05 degrees, 0.4 mm at the focus):
  reconstruction RMS and occlusion-bridging error, and their ratios (goal <= 1.2).

Run: ``python benchmarks/calibration.py [--frames 120] [--seed 0] [--free-principal-point]
[--tracking]``;
prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.blas import single_threaded_blas  # noqa: E402
from core.data.board import BoardSpec  # noqa: E402
from core.data.calibration import CameraCalibration  # noqa: E402
from core.data.calibration_frames import CalibrationFrames  # noqa: E402
from core.data.synth.calibration import (  # noqa: E402
    CALIBRATION_SCENARIOS,
    rig_focus,
    rig_for_seed,
    write_calibration_scenario,
)
from core.vision import Camera, triangulate  # noqa: E402
from core.vision.bundle_adjustment import LensModel  # noqa: E402
from core.vision.rig_calibration import (  # noqa: E402
    CameraViews,
    RigCalibrationConfig,
    calibrate_rig,
    detect_views,
)


def volume_alignment(true: list[CameraCalibration], est: list[CameraCalibration]
                     ) -> tuple[float, np.ndarray, np.ndarray]:
    """The working-volume grid triangulated with ``est`` and aligned rigidly to the truth.

    Returns
    -------
    rms_mm : float
        RMS distance after the alignment, mm.
    R, t : (3, 3), (3,) float64
        The alignment: a point ``Y`` of ``est``'s world is ``R @ Y + t`` in the true world.
    """
    focus = rig_focus(true)
    g = np.arange(-15.0, 15.01, 2.0)
    gz = np.arange(-5.0, 5.01, 2.0)
    X = np.stack(np.meshgrid(g, g, gz, indexing="ij"), -1).reshape(-1, 3) + focus
    true_cams = [Camera.from_calibration(c) for c in true]
    px = np.stack([c.project(X) for c in true_cams], axis=1)
    Y = triangulate([Camera.from_calibration(c) for c in est], px).points_world
    ca, cb = Y.mean(0), X.mean(0)
    U, _, Vt = np.linalg.svd((Y - ca).T @ (X - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    e = np.linalg.norm((Y - ca) @ R.T + cb - X, axis=1)
    return float(np.sqrt(np.mean(e ** 2))), R, cb - R @ ca


def volume_error_mm(true: list[CameraCalibration], est: list[CameraCalibration]) -> float:
    """RMS, mm, of the working-volume grid triangulated with ``est`` after rigid alignment."""
    return volume_alignment(true, est)[0]


def plain_opencv(cams: list[CameraViews], board: BoardSpec) -> tuple[list[CameraCalibration],
                                                                     list[float]]:
    """calibrateCamera per camera, stereoCalibrate to camera 0 with intrinsics fixed."""
    intr = []
    rms = []
    for cam in cams:
        ks = sorted(cam.views)
        obj = [board.corners_board[cam.views[k].ids].astype(np.float32) for k in ks]
        img = [cam.views[k].pixels.astype(np.float32) for k in ks]
        err, K, d, _, _ = cv2.calibrateCamera(obj, img, (cam.width, cam.height), None, None)
        intr.append((K, d.ravel()))
        rms.append(float(err))
    out = [CameraCalibration(cams[0].name, cams[0].width, cams[0].height, intr[0][0],
                             intr[0][1], np.eye(3), np.zeros(3), cams[0].source)]
    for c in range(1, len(cams)):
        obj, p0, pc = [], [], []
        for k in sorted(cams[0].views.keys() & cams[c].views.keys()):
            a, b = cams[0].views[k], cams[c].views[k]
            common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
            if common.size < 6:
                continue
            obj.append(board.corners_board[common].astype(np.float32))
            p0.append(a.pixels[ia].astype(np.float32))
            pc.append(b.pixels[ib].astype(np.float32))
        ret = cv2.stereoCalibrate(obj, p0, pc, intr[0][0], intr[0][1], intr[c][0], intr[c][1],
                                  (cams[0].width, cams[0].height),
                                  flags=cv2.CALIB_FIX_INTRINSIC)
        R, T = ret[5], ret[6]
        out.append(CameraCalibration(cams[c].name, cams[c].width, cams[c].height, intr[c][0],
                                     intr[c][1], R, T.ravel(), cams[c].source))
    return out, rms


def tracking_comparison(true: list[CameraCalibration], est: list[CameraCalibration],
                        seed: int, folder: Path) -> dict[str, float]:
    """Track the standard recording with the true and with the calibrated rig."""
    import dataclasses

    from core.data import load_recording
    from core.data.synth import write_scenario
    from core.experiments.tracking_run import run_recording
    from core.tracking.occlusion import FrameRange

    rec_dir = folder / f"standard_seed{seed}"
    if not (rec_dir / "recording.json").exists():
        write_scenario(rec_dir, "standard", seed)
    # the calibration's world is its first camera; the ground truth is in the synthetic world:
    # the rigid alignment of the working volume (no scale) places the calibrated rig there
    _, Ra, ta = volume_alignment(true, est)
    placed = [dataclasses.replace(e, R=e.R @ Ra.T, t=e.t - e.R @ Ra.T @ ta, frames=t.frames)
              for e, t in zip(est, true, strict=True)]
    out: dict[str, float] = {}
    for label, cams in (("true_rig", None), ("calibrated_rig", placed)):
        rec = load_recording(rec_dir)
        try:
            if cams is not None:
                rec.cameras = tuple(cams)
            m = run_recording(rec, occlusions=[FrameRange.parse("100:180")]).metrics
        finally:
            rec.close()
        assert m is not None
        out[f"{label}_reconstruction_rms_mm"] = m["reconstruction_error_mm"]["rms"]
        out[f"{label}_bridging_mean_mm"] = m["occlusion_bridging_error_mm"]["mean"]
    out["reconstruction_ratio"] = (out["calibrated_rig_reconstruction_rms_mm"]
                                   / out["true_rig_reconstruction_rms_mm"])
    out["bridging_ratio"] = (out["calibrated_rig_bridging_mean_mm"]
                             / out["true_rig_bridging_mean_mm"])
    return out


def main() -> None:
    single_threaded_blas()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--free-principal-point", action="store_true")
    ap.add_argument("--data", help="use this calibration folder (written if missing)")
    ap.add_argument("--tracking", action="store_true",
                    help="also track the standard recording with the true and calibrated rig")
    args = ap.parse_args()
    cfg = CALIBRATION_SCENARIOS["calibration"]
    board = cfg.board
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.data) if args.data else Path(tmp) / "calib"
        t0 = time.perf_counter()
        if not (out / "true_rig.json").exists():
            write_calibration_scenario(out, cfg, args.seed, frame_count=args.frames)
        synth_s = time.perf_counter() - t0
        true = rig_for_seed(cfg.rig, args.seed)
        paths = [out / f"{c.name}.mp4" for c in true]
        t0 = time.perf_counter()
        frames = CalibrationFrames(paths)
        try:
            views = detect_views(frames, board)
            cams = [CameraViews(frames.names[c], str(paths[c].name), *frames.size(c), views[c])
                    for c in range(frames.camera_count)]
        finally:
            frames.close()
        detect_s = time.perf_counter() - t0
        lens = LensModel(fix_principal_point=not args.free_principal_point)
        t1 = time.perf_counter()
        cal = calibrate_rig(cams, board, RigCalibrationConfig(lens=lens))
        adjust_s = time.perf_counter() - t1
        ocv, ocv_rms = plain_opencv(cams, board)
        tracking = (tracking_comparison(true, list(cal.cameras), args.seed, out.parent)
                    if args.tracking else None)

    def focal_errors(est: list[CameraCalibration]) -> list[float]:
        return [float(100.0 * (np.sqrt(e.K[0, 0] * e.K[1, 1]) / np.sqrt(t.K[0, 0] * t.K[1, 1])
                               - 1.0)) for e, t in zip(est, true, strict=True)]

    result = {
        "scenario": "calibration", "seed": args.seed, "frames": args.frames,
        "cameras": len(true), "free_principal_point": args.free_principal_point,
        "synth_s": synth_s,
        "bundle_adjustment": {
            "volume_rms_mm": volume_error_mm(true, list(cal.cameras)),
            "reprojection_rms_px": [c["reprojection_rms_px"] for c in cal.report["cameras"]],
            "focal_error_percent": focal_errors(list(cal.cameras)),
            "principal_point_error_px": [
                float(np.hypot(*(e.K[:2, 2] - t.K[:2, 2])))
                for e, t in zip(cal.cameras, true, strict=True)],
            "triangulation_rms_mm": cal.report["triangulation"]["rms_mm"],
            "calibration_s": detect_s + adjust_s, "detection_s": detect_s,
            "adjustment_s": adjust_s,
        },
        "plain_opencv": {
            "volume_rms_mm": volume_error_mm(true, ocv),
            "reprojection_rms_px": ocv_rms,
            "focal_error_percent": focal_errors(ocv),
        },
        "tracking": tracking,
        "goals": {"volume_rms_mm": 0.02, "reprojection_rms_px": 0.3,
                  "focal_error_percent": 0.5, "calibration_s": 60.0,
                  "tracking_ratio": 1.2},
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
