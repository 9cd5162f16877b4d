"""The synthetic world: physics, geometry, rendering against the written calibration, files."""

from __future__ import annotations

import hashlib
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.data import load_recording
from core.data.synth import SCENARIOS, HeartConfig, PressureConfig, RigConfig, write_scenario
from core.data.synth.motion import (
    HeartMotion,
    lame_radial_displacement,
    marker_sites,
    second_order_response,
)
from core.data.synth.pressure import simulate_pressure
from core.data.synth.rig import make_rig, pixel_rays, project
from core.data.synth.scenarios import SceneRenderer
from core.data.synth.world import build_world
from core.errors import RecordingError

SHORT = 8  # frames of the short recordings


def blob_centroids(img: np.ndarray, hsv_min, hsv_max, min_area: int = 30) -> np.ndarray:
    """Centroids (K, 2) of the connected components of the marker colour range."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(hsv_min), np.array(hsv_max))
    _, _, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    keep = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return cent[1:][keep]


def match(uv: np.ndarray, cen: np.ndarray, tol_px: float = 3.0) -> np.ndarray:
    """Offsets (K, 2) centroid - projection of the projections with a centroid within tol."""
    if len(cen) == 0 or len(uv) == 0:
        return np.zeros((0, 2))
    d = np.linalg.norm(uv[:, None] - cen[None], axis=2)
    j = d.argmin(axis=1)
    ok = d[np.arange(len(uv)), j] < tol_px
    return cen[j[ok]] - uv[ok]


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.fixture(scope="module")
def standard(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("std") / "rec", "standard", 0,
                          frame_count=SHORT)


# ---------------------------------------------------------------------------- physics


def test_lame_solution_satisfies_equilibrium_and_boundary_tractions() -> None:
    a, b, E, nu, p = 50.0, 60.0, 100.0, 0.45, 5.0
    r = np.linspace(a, b, 2001)
    u = lame_radial_displacement(r, p, a, b, E, nu)
    du = np.gradient(u, r, edge_order=2)
    lam = E * nu / ((1 + nu) * (1 - 2 * nu))
    mu = E / (2 * (1 + nu))
    sigma_rr = (lam + 2 * mu) * du + 2 * lam * u / r
    assert sigma_rr[0] == pytest.approx(-p, rel=1e-4)  # inner wall loaded by p
    assert abs(sigma_rr[-1]) < 1e-4 * p  # outer surface free
    # Navier: d/dr (1/r^2 d(r^2 u)/dr) = 0 inside the wall
    div = np.gradient(r**2 * u, r, edge_order=2) / r**2
    assert np.abs(np.gradient(div, r, edge_order=2)[5:-5]).max() < 1e-6


def test_second_order_response_has_unit_gain_and_the_damped_overshoot() -> None:
    x = np.r_[np.zeros(100), np.ones(3000)]
    zeta = 0.4
    q = second_order_response(x, 7.0, zeta)
    assert q[-1] == pytest.approx(1.0, abs=1e-6)
    overshoot = q.max() - 1.0
    assert overshoot == pytest.approx(np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2)), rel=0.02)


def test_pressure_waveform_range_rate_variability_and_dicrotic_notch() -> None:
    cfg = PressureConfig()
    tr = simulate_pressure(cfg, 40.0, np.random.default_rng(3))
    t, p = tr.time_s, tr.pressure_kpa
    onsets = tr.beat_onset_s[(tr.beat_onset_s > 0.0) & (tr.beat_onset_s < 39.0)]
    lows, highs, notches, rises = [], [], 0, []
    for t0, t1 in zip(onsets[:-1], onsets[1:], strict=True):
        sel = (t >= t0) & (t < t1)
        pb, tb = p[sel], t[sel] - t0
        lows.append(pb.min())
        highs.append(pb.max())
        k_peak = int(pb.argmax())
        lo, hi = pb[0], pb.max()
        t10, t90 = (tb[np.argmax(pb > lo + f * (hi - lo))] for f in (0.1, 0.9))
        rises.append(t90 - t10)
        after = pb[k_peak:k_peak + 400]  # 0.4 s after the peak
        dips = np.flatnonzero((after[1:-1] < after[:-2]) & (after[1:-1] < after[2:])) + 1
        if dips.size and after[dips[0]:].max() > after[dips[0]] + 0.1:
            notches += 1
    assert np.median(lows) == pytest.approx(cfg.diastolic_kpa, abs=0.05)
    assert np.median(highs) == pytest.approx(cfg.systolic_kpa, abs=0.05)
    assert 9.0 < p[t >= 0].min() and p[t >= 0].max() < 17.5
    rr = np.diff(onsets)
    assert np.mean(rr) == pytest.approx(60.0 / cfg.heart_rate_bpm, rel=0.05)
    assert 0.015 < np.std(rr) / np.mean(rr) < 0.08
    assert notches >= 0.9 * len(lows)
    assert np.median(rises) < 0.12  # sharp systolic upstroke, s


def test_measured_pressure_in_signals_is_the_truth_plus_a_little_noise(standard: Path) -> None:
    rec = load_recording(standard)
    truth = rec.ground_truth.extras["pressure_true_kpa"]
    err = rec.signals.pressure_kpa - truth
    assert 0.0 < np.std(err) < 0.1
    assert np.all(np.isfinite(rec.signals.pressure_kpa))


def test_inverse_deformation_recovers_the_material_point() -> None:
    rng = np.random.default_rng(1)
    cfg = HeartConfig()
    motion = HeartMotion(cfg, simulate_pressure(PressureConfig(), 2.0, rng), rng)
    n = marker_sites(cfg, rng)
    par = motion.params(np.array([0.18]))
    m = motion.directions(n, par["twist"][0], par["rock"][0])
    assert np.abs(m - n).max() > 1e-3  # the deformation is not trivial
    back = motion.reference_directions(m, par["twist"][0], par["rock"][0])
    assert np.abs(back - n).max() < 1e-5


def test_marker_sites_keep_their_spacing_inside_the_region() -> None:
    cfg = HeartConfig()
    for seed in range(5):
        n = marker_sites(cfg, np.random.default_rng(seed))
        assert n.shape == (cfg.marker_count, 3)
        d = np.linalg.norm(n[:, None] - n[None], axis=2) * cfg.outer_radius_mm
        d[np.diag_indices(len(n))] = np.inf
        assert d.min() >= cfg.marker_min_spacing_mm
        assert np.arccos(n[:, 2]).max() * cfg.outer_radius_mm <= cfg.marker_region_mm + 1e-9


def test_motion_amplitudes_match_the_artificial_heart() -> None:
    world = build_world(SCENARIOS["standard"], 0, SCENARIOS["standard"].frame_count)
    pos = world.ground_truth.positions
    ptp = np.median(pos.max(axis=0) - pos.min(axis=0), axis=0)  # typical marker, mm
    assert 0.9 < ptp[0] < 1.8  # paper: 1.3 mm in x
    assert 1.2 < ptp[1] < 2.3  # 1.7 mm in y
    assert 3.0 < ptp[2] < 4.5  # 3.7 mm out of plane
    ref = world.ground_truth.extras["reference_positions"]
    assert np.linalg.norm(ref, axis=1).min() < 5.0  # apex near the origin
    assert np.abs(pos - ref[None]).max() < 10.0


def test_respiration_adds_a_slow_drift_of_a_few_mm() -> None:
    def slow_ptp(name: str) -> np.ndarray:
        cfg = SCENARIOS[name]
        pos = build_world(cfg, 0, cfg.frame_count).ground_truth.positions.mean(axis=1)
        win = int(round(cfg.fps * 60.0 / cfg.pressure.heart_rate_bpm))
        kernel = np.ones(win) / win
        slow = np.stack([np.convolve(pos[:, i], kernel, "valid") for i in range(3)], axis=1)
        return slow.max(axis=0) - slow.min(axis=0)

    assert slow_ptp("standard").max() < 0.6
    breathing = slow_ptp("breathing")
    assert 2.0 < breathing[1] < 4.0 and breathing.max() < 4.0


def test_late_markers_are_nan_and_invisible_before_they_are_attached() -> None:
    cfg = SCENARIOS["hard"]
    world = build_world(cfg, 0, cfg.frame_count)
    gt = world.ground_truth
    attach = gt.extras["attach_time_s"]
    late = np.flatnonzero(attach > 0)
    assert len(late) == len(cfg.heart.late_marker_attach_s) == 2
    assert np.all(attach[late] >= 5.0)
    t = world.time_s
    for m in late:
        before = t < attach[m]
        assert np.isnan(gt.positions[before, m]).all()
        assert np.isfinite(gt.positions[~before, m]).all()
        assert not gt.visible[before, :, m].any()
        assert gt.visible[~before, :, m].any()
    early = np.flatnonzero(attach == 0)
    assert np.isfinite(gt.positions[:, early]).all()


# ---------------------------------------------------------------------------- the rig


def test_rig_is_the_papers_surround_setup_and_rays_invert_the_calibration() -> None:
    cams = make_rig(RigConfig(), np.random.default_rng(0))
    assert len(cams) == 3
    axes = np.array([c.R[2] for c in cams])
    for i in range(3):
        c = cams[i]
        assert 480.0 < np.linalg.norm(c.center_world) < 520.0
        assert c.dist.size == 5 and 0 < np.abs(c.dist).max() < 1.5
        for j in range(i + 1, 3):
            angle = np.degrees(np.arccos(axes[i] @ axes[j]))
            assert 55.0 < angle < 85.0
        # mm per pixel at the apex, perpendicular to the tilt
        apex_px = project(c, np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
        px_per_mm = np.linalg.norm(apex_px[1:] - apex_px[0], axis=1).max()
        assert 0.1 < 1.0 / px_per_mm < 0.15
        grid = np.stack(np.meshgrid(np.linspace(-20, 660, 9), np.linspace(-20, 500, 7)),
                        axis=-1).reshape(-1, 2)
        far = c.center_world + 500.0 * pixel_rays(c, grid)
        assert np.abs(project(c, far) - grid).max() < 1e-6
        # distortion really acts: the pinhole projection differs at the corners
        pin = (c.K @ (c.R @ far.T + c.t[:, None])).T
        assert np.abs(pin[:, :2] / pin[:, 2:] - grid).max() > 0.3


# ---------------------------------------------------------------------------- rendering


def test_rendered_blobs_agree_with_the_written_calibration(standard: Path) -> None:
    rec = load_recording(standard)
    gt = rec.ground_truth
    offsets, expected = [], 0
    for k in range(0, rec.frame_count, 3):
        for c, cam in enumerate(rec.cameras):
            vis = gt.visible[k, c]
            rvec = cv2.Rodrigues(cam.R)[0]
            uv, _ = cv2.projectPoints(gt.positions[k, vis], rvec, cam.t, cam.K, cam.dist)
            cen = blob_centroids(rec.image(c, k), rec.markers.hsv_min, rec.markers.hsv_max)
            offsets.append(match(uv.reshape(-1, 2), cen))
            expected += int(vis.sum())
    off = np.concatenate(offsets)
    assert len(off) >= 0.85 * expected  # highlights may split a few blobs
    assert np.linalg.norm(off, axis=1).mean() < 0.5
    assert np.abs(off.mean(axis=0)).max() < 0.15  # no systematic shift


def test_marker_coverage_centroid_is_the_exact_perspective_image_centroid() -> None:
    world = build_world(SCENARIOS["standard"], 0, 3)
    scene = SceneRenderer(world)
    st = world.frame_state(1)
    ang = np.linspace(0.0, 2.0 * np.pi, 721)[:-1]
    for cr in scene.cameras:
        idx, corner, cov = cr.marker_coverage(st)
        assert len(idx) == world.ground_truth.positions.shape[1]
        yy, xx = np.mgrid[0:cov.shape[1], 0:cov.shape[2]]
        w = cov.sum(axis=(1, 2))
        cen = np.stack([(cov * xx).sum((1, 2)) / w + corner[:, 0],
                        (cov * yy).sum((1, 2)) / w + corner[:, 1]], axis=1)
        for k, m in enumerate(idx):
            p, n = st.marker_pos[m], st.marker_normal[m]
            e1 = np.cross(n, [1.0, 0.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(n, e1)
            rim = project(cr.cam, p + 2.5 * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2))
            x, y = rim[:, 0], rim[:, 1]
            x1, y1 = np.roll(x, -1), np.roll(y, -1)
            cross = x * y1 - x1 * y
            area = cross.sum() / 2.0
            exact = np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * area)
            assert np.linalg.norm(cen[k] - exact) < 0.03
            assert w[k] == pytest.approx(abs(area), rel=0.01)
            # the projected centre is not the image centroid, but close (perspective bias)
            assert np.linalg.norm(exact - project(cr.cam, p[None])[0]) < 0.1


def test_video_compression_does_not_bias_the_centroids(standard: Path) -> None:
    rec = load_recording(standard)
    world = build_world(SCENARIOS["standard"], 0, SHORT)
    scene = SceneRenderer(world)
    diffs = []
    for k in (0, SHORT - 1):
        for c in range(rec.camera_count):
            raw = blob_centroids(scene.render_camera(k, c), rec.markers.hsv_min,
                                 rec.markers.hsv_max)
            dec = blob_centroids(rec.image(c, k), rec.markers.hsv_min, rec.markers.hsv_max)
            diffs.append(match(raw, dec, tol_px=1.0))
    d = np.concatenate(diffs)
    assert len(d) > 50
    assert np.abs(d.mean(axis=0)).max() < 0.05
    assert np.linalg.norm(d, axis=1).mean() < 0.3


def test_highlights_are_white_and_can_cover_part_of_a_marker() -> None:
    cfg = SCENARIOS["hard"]
    world = build_world(cfg, 0, 2)
    scene = SceneRenderer(world)
    covered = 0
    for c, cr in enumerate(scene.cameras):
        img = scene.render_camera(1, c)
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        inrange = cv2.inRange(hsv, np.array((35, 80, 60)), np.array((85, 255, 255))) > 0
        bright = img.min(axis=2) > 235
        assert bright.sum() > 100  # strong highlights exist
        assert not (bright & inrange).any()  # and are never marker-coloured
        idx, corner, cov = cr.marker_coverage(world.frame_state(1))
        for k in range(len(idx)):
            x0, y0 = corner[k]
            inner = cov[k] > 0.99
            ys, xs = np.nonzero(inner)
            ys, xs = ys + y0, xs + x0
            ok = (xs >= 0) & (xs < img.shape[1]) & (ys >= 0) & (ys < img.shape[0])
            lost = ~inrange[ys[ok], xs[ok]]
            covered += int(lost.mean() > 0.05)
    assert covered >= 1


def test_instrument_hides_markers_and_visible_says_so() -> None:
    base = SCENARIOS["hard"]
    cfg = replace(base, instrument=replace(base.instrument, sweep_start_s=0.0, sweep_end_s=1.0))
    world = build_world(cfg, 0, 31)
    gt = world.ground_truth
    cover = gt.extras["instrument_cover_fraction"]
    hidden = cover > cfg.instrument.hidden_fraction
    assert hidden.any()
    assert not gt.visible[hidden].any()
    # parallax: a marker hidden in one camera is seen by another at the same frame
    assert (hidden & gt.visible.any(axis=1, keepdims=True)).any()
    k = int(np.argmax(hidden.sum(axis=(1, 2))))
    scene = SceneRenderer(world)
    checked = 0
    for c, cr in enumerate(scene.cameras):
        img = scene.render_camera(k, c)
        cen = blob_centroids(img, (35, 80, 60), (85, 255, 255))
        uv = project(cr.cam, np.nan_to_num(gt.positions[k]))
        near = (np.linalg.norm(uv[:, None] - cen[None], axis=2).min(axis=1) < 3.0
                if len(cen) else np.zeros(len(uv), bool))
        fully = cover[k, c] > 0.99
        assert not near[fully].any()  # a fully covered marker leaves no blob
        assert near[gt.visible[k, c]].mean() > 0.5  # visible ones are there (some split by glare)
        checked += int(fully.sum())
    assert checked >= 1


# ---------------------------------------------------------------------------- files


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_each_scenario_writes_a_loadable_recording(name: str, tmp_path: Path) -> None:
    cfg = SCENARIOS[name]
    folder = write_scenario(tmp_path / name, name, 5, frame_count=3)
    rec = load_recording(folder)
    assert rec.frame_count == 3
    assert rec.fps == cfg.fps
    assert rec.camera_count == cfg.rig.camera_count
    assert rec.metadata["synthetic"]["scenario"] == name
    assert rec.metadata["synthetic"]["seed"] == 5
    gt = rec.ground_truth
    assert gt.positions.shape == (3, cfg.heart.marker_count, 3)
    assert gt.visible.shape == (3, cfg.rig.camera_count, cfg.heart.marker_count)
    assert gt.extras["reference_positions"].shape == (cfg.heart.marker_count, 3)
    for cam in rec.cameras:
        if cfg.rig.calibration == "P":
            assert cam.dist.size == 0
        else:
            assert cam.dist.size == 5 and np.any(cam.dist != 0)
    # the written calibration (P matrices decomposed on load, for stereo) fits the pixels
    offsets, expected = [], 0
    for c, cam in enumerate(rec.cameras):
        img = rec.image(c, 2)
        assert img.shape == (cam.height, cam.width, 3)
        vis = gt.visible[2, c]
        rvec = cv2.Rodrigues(cam.R)[0]
        uv, _ = cv2.projectPoints(gt.positions[2, vis], rvec, cam.t, cam.K,
                                  cam.dist if cam.dist.size else None)
        cen = blob_centroids(img, rec.markers.hsv_min, rec.markers.hsv_max)
        offsets.append(match(uv.reshape(-1, 2), cen))
        expected += int(vis.sum())
    off = np.linalg.norm(np.concatenate(offsets), axis=1)
    assert len(off) >= 0.5 * expected
    assert np.median(off) < 0.5


def test_same_scenario_and_seed_give_identical_files(tmp_path: Path, standard: Path) -> None:
    again = write_scenario(tmp_path / "again", "standard", 0, frame_count=SHORT)
    assert digest(again) == digest(standard)
    other = write_scenario(tmp_path / "other", "standard", 1, frame_count=2)
    assert digest(other)["ground_truth.npz"] != digest(standard)["ground_truth.npz"]


def test_write_scenario_refuses_unknown_names_and_existing_recordings(standard: Path) -> None:
    with pytest.raises(ValueError, match="unknown scenario 'nope'.*standard.*fast"):
        write_scenario(standard.parent / "x", "nope", 0, frame_count=2)
    with pytest.raises(RecordingError, match="already exists"):
        write_scenario(standard, "standard", 0, frame_count=2)
    with pytest.raises(ValueError, match="frame_count"):
        write_scenario(standard.parent / "y", "standard", 0, frame_count=0)
    with pytest.raises(ValueError, match="seed must be a non-negative"):
        write_scenario(standard.parent / "z", "standard", -1, frame_count=2)


def test_a_one_frame_recording_is_valid(tmp_path: Path) -> None:
    rec = load_recording(write_scenario(tmp_path / "one", "hard", 2**40, frame_count=1))
    assert rec.frame_count == 1 and rec.ground_truth.positions.shape[0] == 1
    assert np.isfinite(rec.signals.pressure_kpa).all()
    assert 9.0 < rec.ground_truth.extras["pressure_true_kpa"][0] < 17.0


def test_bundled_sample_is_what_the_code_makes() -> None:
    folder = Path(__file__).resolve().parents[2] / "sample_data" / "standard"
    rec = load_recording(folder)
    meta = rec.metadata["synthetic"]
    assert (meta["scenario"], meta["seed"]) == ("standard", 0)
    world = build_world(SCENARIOS["standard"], 0, rec.frame_count)
    np.testing.assert_allclose(rec.ground_truth.positions, world.ground_truth.positions,
                               rtol=0, atol=1e-9)
    np.testing.assert_array_equal(rec.ground_truth.visible, world.ground_truth.visible)
    np.testing.assert_allclose(rec.signals.pressure_kpa, world.signals.pressure_kpa, atol=1e-6)
    for c, cam in enumerate(rec.cameras):
        np.testing.assert_allclose(cam.K, world.cameras[c].K, atol=1e-9)
    scene = SceneRenderer(world)
    k = rec.frame_count // 2
    raw = scene.render_camera(k, 1).astype(float)
    same = np.abs(rec.image(1, k) - raw).mean()  # only the compression differs
    moved = np.abs(rec.image(1, k + 3) - raw).mean()  # 0.1 s later
    assert same < 5.0 and same < 0.6 * moved


def test_rendering_follows_the_distortion_of_the_calibration() -> None:
    # a strongly distorting lens, so that ignoring the distortion would show near the centre
    base = SCENARIOS["standard"]
    cfg = replace(base, rig=replace(base.rig, distortion=(-4.0, 6.0, 3e-3, -3e-3, 0.0)))
    world = build_world(cfg, 0, 2)
    scene = SceneRenderer(world)
    with_dist, pinhole = [], []
    for c, cam in enumerate(world.cameras):
        cen = blob_centroids(scene.render_camera(1, c), (35, 80, 60), (85, 255, 255))
        pts = world.ground_truth.positions[1, world.ground_truth.visible[1, c]]
        rvec = cv2.Rodrigues(cam.R)[0]
        uv, _ = cv2.projectPoints(pts, rvec, cam.t, cam.K, cam.dist)
        uv0, _ = cv2.projectPoints(pts, rvec, cam.t, cam.K, None)
        with_dist.append(np.linalg.norm(match(uv.reshape(-1, 2), cen, 5.0), axis=1))
        pinhole.append(np.linalg.norm(match(uv0.reshape(-1, 2), cen, 5.0), axis=1))
    assert np.concatenate(with_dist).mean() < 0.2
    assert np.concatenate(pinhole).mean() > 0.5


@pytest.mark.parametrize(("make", "message"), [
    (lambda: PressureConfig(systolic_kpa=9.0), "systolic_kpa must be above diastolic_kpa"),
    (lambda: HeartConfig(wall_thickness_mm=70.0), "wall_thickness_mm must be between"),
    (lambda: HeartConfig(marker_count=1, late_marker_attach_s=(1.0, 2.0)),
     "late_marker_attach_s must be at most marker_count"),
    (lambda: RigConfig(camera_count=4), "camera_count must be 2 or 3"),
    (lambda: replace(SCENARIOS["standard"], fps=0.0), "fps must be positive"),
])
def test_configurations_refuse_impossible_values(make, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make()


def test_too_many_markers_for_the_region_is_reported() -> None:
    from core.errors import HeartTrackerError

    cfg = HeartConfig(marker_count=80, marker_region_mm=15.0)
    with pytest.raises(HeartTrackerError, match="markers do not fit"):
        marker_sites(cfg, np.random.default_rng(0))
