"""Hostile and odd recordings: every number in a plausible range, strict JSON types, files the
file system or a parser chokes on, spreadsheet-saved CSV, recordings without pressure, frame
errors that name the file and frame, and loader warnings that reach every command.

Each refusal is a RecordingError whose message is one line naming the file and the field.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.data import GroundTruth, Signals, load_recording
from core.data.checks import PRESSURE_RANGE_KPA
from core.data.estimates import TrackerEstimates
from core.data.evaluation import evaluate
from core.data.signals import NO_PRESSURE, read_signals, write_signals
from core.errors import RecordingError
from tests.data.test_recording import FRAMES, write_small


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid 12-frame recording: cam0 and cam1 videos (cam1 a P matrix), cam2 PNG folder."""
    return write_small(tmp_path_factory.mktemp("pristine") / "rec")


@pytest.fixture
def rec_dir(pristine: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(pristine, tmp_path / "rec"))


def _meta(d: Path) -> dict:
    return json.loads((d / "recording.json").read_text())


def _write_meta_text(d: Path, meta: dict, raw: str | None = None) -> None:
    """Write ``meta``; the string value ``"@RAW@"`` becomes ``raw`` literally (1e999, ...)."""
    text = json.dumps(meta)
    if raw is not None:
        text = text.replace('"@RAW@"', raw)
    (d / "recording.json").write_text(text)


def _refused(d: Path, *words: str) -> str:
    with pytest.raises(RecordingError) as info:
        load_recording(d)
    msg = str(info.value)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


def _signals_lines(d: Path) -> list[str]:
    return (d / "signals.csv").read_text().splitlines()


def _run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True,
                          text=True, timeout=120)


# ------------------------------------------------------------------ item: plausible ranges

Setter = Callable[[dict], None]


def _set(path: tuple[object, ...]) -> Callable[[object], Setter]:
    def with_value(value: object) -> Setter:
        def f(meta: dict) -> None:
            obj = meta
            for key in path[:-1]:
                obj = obj[key]  # type: ignore[index]
            obj[path[-1]] = value  # type: ignore[index]
        return f
    return with_value


FIELDS: dict[str, tuple[Callable[[object], Setter], str]] = {
    # name: (setter, words that the message must hold)
    "fps": (_set(("fps",)), '"fps"'),
    "frame_count": (_set(("frame_count",)), '"frame_count"'),
    "width": (_set(("cameras", 0, "width")), "width"),
    "height": (_set(("cameras", 0, "height")), "height"),
    "marker diameter": (_set(("markers", "diameter_mm")), "markers.diameter_mm"),
    "fx": (_set(("cameras", 0, "K", 0, 0)), "K"),
    "fy": (_set(("cameras", 0, "K", 1, 1)), "K"),
    "cx": (_set(("cameras", 0, "K", 0, 2)), "K"),
    "cy": (_set(("cameras", 0, "K", 1, 2)), "K"),
    "k1": (_set(("cameras", 0, "dist", 0)), "dist"),
    "p1": (_set(("cameras", 0, "dist", 2)), "dist"),
    "t": (_set(("cameras", 0, "t", 2)), "t"),
    "P": (_set(("cameras", 1, "P", 0, 3)), "P"),
    "hsv": (_set(("markers", "hsv_max", 0)), "hsv_max"),
}
ABSURD = {"1e300": "1e300", "1e999": "1e999", "zero": "0", "negative": "-1e3"}


@pytest.mark.parametrize("value", sorted(ABSURD))
@pytest.mark.parametrize("field", sorted(FIELDS))
def test_absurd_numbers_are_refused_naming_the_field(field: str, value: str,
                                                     rec_dir: Path) -> None:
    setter, words = FIELDS[field]
    meta = _meta(rec_dir)
    setter("@RAW@")(meta)
    _write_meta_text(rec_dir, meta, ABSURD[value])
    if (field in ("cx", "cy", "k1", "p1", "t") and value == "zero") or \
            (field in ("k1", "t") and value == "negative"):
        load_recording(rec_dir).close()  # no distortion, t = 0, a camera 1 m away: plausible
        return
    if field == "P" and value in ("zero", "negative"):
        # P is scale-free: its last column is the camera position, these stay plausible
        # or are refused for what they make of the camera (centre, baseline)
        try:
            load_recording(rec_dir).close()
        except RecordingError as e:
            assert "\n" not in str(e) and "recording.json" in str(e)
        return
    msg = _refused(rec_dir, "recording.json", words)
    assert "Traceback" not in msg


def test_plausible_rigs_load(rec_dir: Path) -> None:
    """The ranges are wide: a high-speed camera, a long lens, strong distortion, a far rig."""
    meta = _meta(rec_dir)
    meta["fps"] = 30.0
    cam = meta["cameras"][0]
    cam["K"][0][0] = cam["K"][1][1] = 64 * 200.0  # a 0.3 degree field of view
    cam["dist"] = [-0.9, 0.7, 0.01, -0.01, -0.2]
    meta["markers"]["diameter_mm"] = 0.5
    _write_meta_text(rec_dir, meta)
    rec = load_recording(rec_dir)
    assert rec.cameras[0].K[0, 0] == 12800.0 and rec.markers.diameter_mm == 0.5
    rec.close()


@pytest.mark.parametrize("text, words", [
    ("1e300", "pressure_kpa 1e300 lies outside"),
    ("1e999", "pressure_kpa 1e999 lies outside"),
    ("-500", "pressure_kpa -500 lies outside"),
    ("inf", "'inf' is not a number"),
    ("NaN", "'NaN' is not a number (leave the field empty"),
    ("1_000", "'1_000' is not a number"),
])
def test_absurd_pressure_samples_are_refused(text: str, words: str, rec_dir: Path) -> None:
    lines = _signals_lines(rec_dir)
    f, t, _ = lines[5].split(",")
    lines[5] = f"{f},{t},{text}"
    (rec_dir / "signals.csv").write_text("\n".join(lines) + "\n")
    _refused(rec_dir, "signals.csv", "line 6", words)
    assert PRESSURE_RANGE_KPA[0] < 0 < 30 < PRESSURE_RANGE_KPA[1]  # gauge and cardiac values


# ------------------------------------------------------------------ item: fps against time_s


@pytest.mark.parametrize("fps", [60.0, 25.0, 1e9])
def test_fps_that_disagrees_with_time_s_is_refused(fps: float, rec_dir: Path) -> None:
    meta = _meta(rec_dir)
    meta["fps"] = fps
    _write_meta_text(rec_dir, meta)
    if fps == 1e9:
        _refused(rec_dir, "recording.json", '"fps"', "100000")
    else:
        _refused(rec_dir, "signals.csv", f"fps {fps:g}", "30 fps")


def test_real_acquisition_jitter_passes_the_fps_check(rec_dir: Path) -> None:
    rng = np.random.default_rng(11)
    t = np.arange(FRAMES) / 29.97 + rng.uniform(-0.004, 0.004, FRAMES)  # NTSC, 4 ms jitter
    t = np.round(t, 3)  # millisecond timestamps
    sig = read_signals(rec_dir / "signals.csv", FRAMES)
    write_signals(rec_dir / "signals.csv", Signals(sig.frame, t, sig.pressure_kpa))
    rec = load_recording(rec_dir)  # recording.json says 30 fps
    assert rec.fps == 30.0
    rec.close()


# ------------------------------------------------------------------ item: strict JSON


def test_deep_nesting_is_one_line(rec_dir: Path) -> None:
    meta = _meta(rec_dir)
    for depth in (100, 100_000):
        _write_meta_text(rec_dir, dict(meta, extra="@RAW@"), "[" * depth + "]" * depth)
        _refused(rec_dir, "recording.json", "nested too deeply")


def test_lone_surrogate_in_a_camera_name_is_refused(rec_dir: Path) -> None:
    meta = _meta(rec_dir)
    meta["cameras"][0]["name"] = "@RAW@"
    _write_meta_text(rec_dir, meta, '"cam\\ud800"')
    msg = _refused(rec_dir, "recording.json", "lone surrogate", "cameras[0].name")
    msg.encode("utf-8")  # printable
    r = _run_cli("info", str(rec_dir))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_control_characters_in_names_and_paths_are_refused(rec_dir: Path) -> None:
    meta = _meta(rec_dir)
    meta["cameras"][0]["frames"] = "cam0\n.mp4"
    _write_meta_text(rec_dir, meta)
    _refused(rec_dir, "recording.json", "control character")


def test_path_too_long_is_one_line(rec_dir: Path, tmp_path: Path) -> None:
    _refused(tmp_path / ("a" * 300), "File name too long")
    meta = _meta(rec_dir)
    meta["cameras"][0]["frames"] = "b" * 254 + ".mp4"
    _write_meta_text(rec_dir, meta)
    _refused(rec_dir, "too long")
    r = _run_cli("info", str(tmp_path / ("a" * 300)))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


@pytest.mark.parametrize("raw, words", [
    ("true", "unknown format version true"),
    ("1.0", "unknown format version 1.0"),
    ('"1"', 'unknown format version "1"'),
])
def test_version_must_be_the_integer_one(raw: str, words: str, rec_dir: Path) -> None:
    _write_meta_text(rec_dir, dict(_meta(rec_dir), version="@RAW@"), raw)
    _refused(rec_dir, "recording.json", words)


@pytest.mark.parametrize("change, words", [
    (lambda m: m.update(frame_count=True), '"frame_count" must be an integer'),
    (lambda m: m.update(fps="30"), '"fps" must be a number'),
    (lambda m: m["cameras"][0].update(width=64.0), "width must be an integer"),
    (lambda m: m["cameras"][0]["K"][0].__setitem__(0, "90"), "K must be a 3x3 array"),
    (lambda m: m["cameras"][0]["K"][2].__setitem__(2, True), "K must be a 3x3 array"),
    (lambda m: m["cameras"][0].update(t=[0, 0]), "t must be a 3 array"),
    (lambda m: m["markers"].update(hsv_min=[35.0, 80, 60]), "hsv_min must be three integers"),
    (lambda m: m["cameras"][0].update(dist={"k1": 0}), "dist must be a list"),
    (lambda m: m.update(signals=["signals.csv"]), '"signals" must be a path'),
])
def test_types_are_strict(change: Setter, words: str, rec_dir: Path) -> None:
    meta = _meta(rec_dir)
    change(meta)
    _write_meta_text(rec_dir, meta)
    _refused(rec_dir, "recording.json", words)


@pytest.mark.parametrize("text, words", [
    ('{"format": "heart-recording", "version": 1, "fps": NaN}', "NaN is not a JSON number"),
    ('{"format": "heart-recording", "version": 1, "version": 1}', "'version' appears twice"),
    ('{"format": "heart-recording", "frame_count": 1' + "0" * 5000 + "}", "invalid JSON"),
    ("\ufeff[1, 2]", "must hold one JSON object"),
])
def test_lenient_json_is_refused(text: str, words: str, rec_dir: Path) -> None:
    (rec_dir / "recording.json").write_text(text, encoding="utf-8")
    _refused(rec_dir, "recording.json", words)


def test_cameras_at_the_same_place_are_refused(rec_dir: Path) -> None:
    meta = _meta(rec_dir)
    meta["cameras"][2]["R"], meta["cameras"][2]["t"] = meta["cameras"][0]["R"], \
        meta["cameras"][0]["t"]
    _write_meta_text(rec_dir, meta)
    _refused(rec_dir, "recording.json", "sit at the same place")


# ------------------------------------------------------------------ item: signals.csv


def test_utf8_bom_and_utf16_are_accepted(rec_dir: Path) -> None:
    text = (rec_dir / "signals.csv").read_text()
    expected = read_signals(rec_dir / "signals.csv", FRAMES)
    for data in (b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode("utf-8"),
                 text.encode("utf-16")):
        (rec_dir / "signals.csv").write_bytes(data)
        rec = load_recording(rec_dir)
        np.testing.assert_array_equal(rec.signals.pressure_kpa, expected.pressure_kpa)
        rec.close()


@pytest.mark.parametrize("how", ["no column", "every sample empty"])
def test_a_recording_without_pressure(how: str, rec_dir: Path) -> None:
    lines = _signals_lines(rec_dir)
    if how == "no column":
        lines = [",".join(x.split(",")[:2]) for x in lines]
    else:
        lines = lines[:1] + [",".join(x.split(",")[:2]) + "," for x in lines[1:]]
    (rec_dir / "signals.csv").write_text("\n".join(lines) + "\n")
    rec = load_recording(rec_dir)
    assert not rec.signals.has_pressure and rec.signals.pressure_kpa.shape == (FRAMES,)
    assert np.isnan(rec.signals.pressure_kpa).all() and rec.signals.missing_frames.size == 0
    assert f"pressure    none: {NO_PRESSURE}" in rec.summary()
    assert not any("pressure sample" in w for w in rec.warnings)
    rec.close()
    info = _run_cli("info", str(rec_dir))
    assert info.returncode == 0 and NO_PRESSURE in info.stdout, info.stderr
    # the pressure-driven tracker says the same; without --load it tracks with the latent
    # load (tests/tracking/test_session_latent.py)
    track = _run_cli("track", str(rec_dir), "--out", str(rec_dir.parent / "out"),
                     "--load", "pressure")
    assert track.returncode == 2 and "Traceback" not in track.stderr
    last = track.stderr.strip().splitlines()[-1]
    assert last.startswith("heart-tracker: error: ") and NO_PRESSURE in last, track.stderr


def test_ecg_column_round_trip_and_pressure_column_only_with_pressure(tmp_path: Path) -> None:
    n = 6
    t = np.arange(n) / 30.0
    ecg = np.array([0.1, 1.2, np.nan, -0.2, 0.3, 0.0])
    write_signals(tmp_path / "s.csv", Signals(np.arange(n), t, np.full(n, np.nan), ecg))
    assert (tmp_path / "s.csv").read_text().splitlines()[0] == "frame,time_s,ecg_mv"
    back = read_signals(tmp_path / "s.csv", n)
    assert not back.has_pressure and back.has_ecg
    np.testing.assert_allclose(back.ecg_mv, ecg)
    assert list(back.missing_ecg_frames) == [2]
    write_signals(tmp_path / "p.csv", Signals(np.arange(n), t, np.arange(n) + 10.0))
    assert (tmp_path / "p.csv").read_text().splitlines()[0] == "frame,time_s,pressure_kpa"
    assert read_signals(tmp_path / "p.csv", n).ecg_mv is None


def test_unknown_columns_are_ignored_with_a_warning(rec_dir: Path) -> None:
    lines = _signals_lines(rec_dir)
    lines = [x + (",note" if i == 0 else ",x") for i, x in enumerate(lines)]
    (rec_dir / "signals.csv").write_text("\n".join(lines) + "\n")
    rec = load_recording(rec_dir)
    assert any("['note'] are not part of the format" in w for w in rec.warnings)
    rec.close()


def test_duplicate_columns_and_ragged_rows_are_refused(rec_dir: Path) -> None:
    lines = _signals_lines(rec_dir)
    (rec_dir / "signals.csv").write_text("\n".join([lines[0] + ",time_s"] + lines[1:]) + "\n")
    _refused(rec_dir, "signals.csv", "['time_s'] more than once")
    lines[4] += ",7"
    (rec_dir / "signals.csv").write_text("\n".join(lines) + "\n")
    _refused(rec_dir, "signals.csv", "line 5: 4 fields, the header has 3")


# ------------------------------------------------------------------ item: every frame checked


def _png_bytes(w: int, h: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((h, w, 3), 90, np.uint8))
    assert ok
    return buf.tobytes()


def _corrupt_png(data: bytes) -> bytes:
    b = bytearray(data)
    i = data.index(b"IDAT") + 8  # inside the compressed pixels
    b[i:i + 8] = b"\x00" * 8
    return bytes(b)


@pytest.mark.parametrize("damage, words", [
    (lambda p: p.write_bytes(_corrupt_png(p.read_bytes())), "fails its checksum"),
    (lambda p: p.write_bytes(p.read_bytes()[:200]), "truncated PNG"),
    (lambda p: p.write_bytes(_png_bytes(80, 48)), "frame 6 is 80x48, calibration says 64x48"),
    (lambda p: p.write_bytes(b"GIF89a" + b"\x00" * 40), "not a PNG file"),
])
def test_a_bad_middle_frame_is_named_by_info_and_by_the_reader(
        damage: Callable[[Path], None], words: str, rec_dir: Path, capfd: pytest.CaptureFixture
) -> None:
    bad = rec_dir / "cam2" / "000006.png"
    damage(bad)
    msg = _refused(rec_dir, "000006.png", words)
    assert "camera 'cam2'" in msg and "frame 6" in msg
    rec = load_recording(rec_dir, check_frames=False)  # the tracker's reading says the same
    with pytest.raises(RecordingError) as info:
        rec.image(2, 6)
    assert "000006.png" in str(info.value) and "frame 6" in str(info.value)
    rec.close()
    assert capfd.readouterr().err == ""  # no libpng line beside the message


def test_a_truncated_jpeg_frame_is_named(rec_dir: Path, capfd: pytest.CaptureFixture) -> None:
    folder = rec_dir / "cam2"
    for p in sorted(folder.glob("*.png")):
        ok, buf = cv2.imencode(".jpg", cv2.imread(str(p)))
        p.unlink()
        p.with_suffix(".jpg").write_bytes(buf.tobytes())
    load_recording(rec_dir).close()  # intact JPEGs load
    bad = folder / "000004.jpg"
    bad.write_bytes(bad.read_bytes()[:-300])
    _refused(rec_dir, "000004.jpg", "frame 4", "truncated JPEG")
    assert capfd.readouterr().err == ""  # libjpeg's "Premature end of JPEG file" never shown


def test_opencv_and_ffmpeg_logs_stay_off_stderr(rec_dir: Path, capfd: pytest.CaptureFixture
                                               ) -> None:
    capfd.readouterr()
    (rec_dir / "cam0.mp4").write_bytes(b"this is not a video" * 100)  # "moov atom not found"
    _refused(rec_dir, "cam0.mp4", "unreadable video")
    assert capfd.readouterr().err == ""
    r = _run_cli("info", str(rec_dir))
    assert r.returncode == 2 and len(r.stderr.splitlines()) == 1, r.stderr
    assert "moov" not in r.stderr


# ------------------------------------------------------------------ item: warnings everywhere


def test_loader_warnings_reach_info(rec_dir: Path) -> None:
    rec = load_recording(rec_dir)
    assert len(rec.warnings) == 1 and "1 frame(s) lack a pressure sample (frames 3)" in \
        rec.warnings[0]
    rec.close()
    r = _run_cli("info", str(rec_dir))
    assert r.returncode == 0
    assert r.stderr.splitlines() == [f"warning: {w}" for w in rec.warnings]


def test_loader_warnings_reach_track_before_it_works(rec_dir: Path) -> None:
    lines = _signals_lines(rec_dir)  # no pressure (refused at once with --load pressure)
    lines = [",".join(x.split(",")[:2]) + (",note" if i == 0 else ",x")  # and a stray column
             for i, x in enumerate(lines)]
    (rec_dir / "signals.csv").write_text("\n".join(lines) + "\n")
    r = _run_cli("track", str(rec_dir), "--out", str(rec_dir.parent / "out"),
                 "--load", "pressure")
    assert r.returncode == 2
    assert any(x.startswith("warning: ") and "['note']" in x for x in r.stderr.splitlines())


# ------------------------------------------------------------------ item: meaningless truth


def _write_truth(d: Path, positions: np.ndarray) -> None:
    np.savez(d / "ground_truth.npz", positions=positions)


def test_integer_and_all_nan_truth_warn(rec_dir: Path) -> None:
    _write_truth(rec_dir, np.zeros((FRAMES, 2, 3), np.int32))
    rec = load_recording(rec_dir)
    assert any("integer-typed (int32)" in w for w in rec.warnings), rec.warnings
    assert rec.ground_truth is not None and rec.ground_truth.positions.dtype == np.float64
    rec.close()
    _write_truth(rec_dir, np.full((FRAMES, 2, 3), np.nan))
    rec = load_recording(rec_dir)
    assert any("no finite value" in w and "not meaningful" in w for w in rec.warnings)
    rec.close()
    for bad, words in ((np.full((FRAMES, 2, 3), np.inf), "infinite"),
                       (np.full((FRAMES, 2, 3), 1e300), "beyond"),
                       (np.zeros((FRAMES, 0, 3)), "1 <= M"),
                       (np.zeros((FRAMES, 2, 3), bool), "must be a float array")):
        _write_truth(rec_dir, bad)
        _refused(rec_dir, "ground_truth.npz", words)


def _estimates(truth: np.ndarray, offset_mm: float, rng: np.random.Generator
               ) -> TrackerEstimates:
    T, M, _ = truth.shape
    est = truth + offset_mm + rng.normal(scale=0.1, size=truth.shape)
    cov = np.broadcast_to(np.eye(3) * 0.01, (T, M, 3, 3)).copy()
    phase = (np.arange(T) >= 5).astype(np.int8)
    return TrackerEstimates(np.arange(T) / 30.0, np.arange(M, dtype=np.int64), est.mean(axis=0),
                            est, cov, est, est.copy(), phase, np.zeros(T, bool))


def test_evaluation_warns_when_truth_is_far_from_every_landmark() -> None:
    rng = np.random.default_rng(3)
    truth = rng.uniform(-30, 30, (1, 6, 3)) + np.zeros((40, 1, 1))
    assert evaluate(_estimates(truth, 0.0, rng), GroundTruth(truth))["warnings"] == []
    near = evaluate(_estimates(truth, 5.0, rng), GroundTruth(truth))  # 8.7 mm < 15 mm
    assert near["warnings"] == []
    far = evaluate(_estimates(truth, 100.0, rng), GroundTruth(truth))
    assert len(far["warnings"]) == 1 and "not meaningful" in far["warnings"][0]
    median = float(re.search(r"lie (\S+) mm \(median\)", far["warnings"][0]).group(1))
    assert median > 100.0  # every landmark moved by (100, 100, 100) mm
    nan = evaluate(_estimates(truth, 0.0, rng), GroundTruth(np.full_like(truth, np.nan)))
    assert "all NaN" in nan["warnings"][0]
    json.dumps(far)  # still JSON-ready


@pytest.mark.parametrize("name", ["line\nbreak", "undecodable-\udcff"])
def test_an_odd_folder_name_is_said_on_one_printable_line(name: str, tmp_path: Path) -> None:
    msg = _refused(tmp_path / name, "no such recording folder")
    msg.encode("utf-8")


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".bmp", ".tif"])
def test_image_headers_of_every_format_give_the_size_and_catch_truncation(
        suffix: str, tmp_path: Path, capfd: pytest.CaptureFixture) -> None:
    from core.data.frames import image_size

    img = np.random.default_rng(0).integers(0, 255, (37, 53, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(suffix, img)
    data = buf.tobytes()
    assert image_size(tmp_path / f"a{suffix}", data) == (53, 37)
    with pytest.raises(ValueError):
        image_size(tmp_path / f"a{suffix}", data[: len(data) // 2])
    with pytest.raises(ValueError):
        image_size(tmp_path / f"a{suffix}", b"")
    assert capfd.readouterr().err == ""  # libtiff's complaints too: OpenCV's log is silent
