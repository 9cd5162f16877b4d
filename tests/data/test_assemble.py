"""assemble: a recording from a rig, videos and a DAQ file; every refusal leaves nothing."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.data import load_recording
from core.data.assemble import DaqSpec, assemble_recording, read_daq, resample
from core.data.rig import Rig, load_rig, save_rig
from core.errors import OutputError, RecordingError
from tests.data.test_rig import assert_same_cameras, make_rig

FPS = 25.0


def write_video(path: Path, frames: int, size: tuple[int, int] = (64, 48),
                seed: int = 0) -> Path:
    """A tiny mp4 of random frames (seeded)."""
    rng = np.random.default_rng(seed)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, size)
    assert w.isOpened()
    for _ in range(frames):
        w.write(rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8))
    w.release()
    return path


def write_daq(path: Path, t: np.ndarray, columns: dict[str, np.ndarray]) -> Path:
    lines = [",".join(["Time", *columns])]
    for k, x in enumerate(t):
        lines.append(",".join([f"{x:.6f}", *("" if not np.isfinite(v[k]) else f"{v[k]:.9f}"
                                             for v in columns.values())]))
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A rig of three 64x48 cameras, three 8-frame videos, a 1 kHz DAQ file, and odd inputs."""
    base = tmp_path_factory.mktemp("lab")
    files = {"rig": save_rig(base / "rig.json", make_rig(3, seed=7))}
    for i in range(3):
        files[f"cam{i}"] = write_video(base / f"cam{i}.mp4", 8, seed=i)
    files["short"] = write_video(base / "short.mp4", 7)
    files["big"] = write_video(base / "big.mp4", 8, size=(80, 48))
    t = np.arange(-0.5, 1.0, 0.001)
    files["daq"] = write_daq(base / "daq.csv", t, {"P_mmHg": 90 + 20 * t, "ECG": np.sin(t)})
    return files


def _videos(lab: dict[str, Path], **swap: str) -> dict[str, Path]:
    return {f"cam{i}": lab[swap.get(f"cam{i}", f"cam{i}")] for i in range(3)}


def _spec(**kw: object) -> DaqSpec:
    return DaqSpec(columns={"pressure_kpa": "P_mmHg", "ecg_mv": "ECG"},
                   scales={"pressure_kpa": 0.133322}, **kw)  # type: ignore[arg-type]


def test_assembled_recording_loads_with_the_rig_and_resampled_signals(
        lab: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "rec"
    rec = assemble_recording(out, load_rig(lab["rig"]), _videos(lab), lab["daq"],
                             rig_path=lab["rig"], daq=_spec(offset_s=0.25))
    try:
        assert rec.frame_count == 8 and rec.fps == FPS
        assert_same_cameras(rec.cameras, load_rig(lab["rig"]).cameras, tol=0.0)
        frame_t = 0.25 + np.arange(8) / FPS
        np.testing.assert_allclose(rec.signals.time_s, frame_t, atol=1e-6)
        # linear in time: interpolation is exact (up to the CSV's digits)
        np.testing.assert_allclose(rec.signals.pressure_kpa, 0.133322 * (90 + 20 * frame_t),
                                   atol=1e-6)
        assert rec.signals.ecg_mv is not None
        np.testing.assert_allclose(rec.signals.ecg_mv, np.sin(frame_t), atol=1e-6)
        assert rec.image(2, 7).shape == (48, 64, 3)
        assert rec.metadata["assembled"]["columns"] == {"pressure_kpa": "P_mmHg",
                                                        "ecg_mv": "ECG"}
    finally:
        rec.close()
    assert sorted(p.name for p in out.iterdir()) == ["cam0.mp4", "cam1.mp4", "cam2.mp4",
                                                     "recording.json", "signals.csv"]
    assert (out / "cam1.mp4").read_bytes() == lab["cam1"].read_bytes()
    assert os.stat(out / "cam1.mp4").st_ino != os.stat(lab["cam1"]).st_ino


def test_link_hard_links_and_camera_order_follows_the_rig(lab: dict[str, Path],
                                                          tmp_path: Path) -> None:
    videos = dict(reversed(list(_videos(lab).items())))
    rec = assemble_recording(tmp_path / "rec", load_rig(lab["rig"]), videos, lab["daq"],
                             daq=_spec(), link=True)
    rec.close()
    assert [c.name for c in rec.cameras] == ["cam0", "cam1", "cam2"]
    assert os.stat(tmp_path / "rec" / "cam0.mp4").st_ino == os.stat(lab["cam0"]).st_ino


def test_image_folders_need_fps_and_missing_samples_become_empty(lab: dict[str, Path],
                                                                 tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    videos = {}
    for i in range(3):
        d = tmp_path / f"images{i}"
        d.mkdir()
        for k in range(5):
            cv2.imwrite(str(d / f"{k:04d}.png"), rng.integers(0, 255, (48, 64, 3), np.uint8))
        videos[f"cam{i}"] = d
    t = np.arange(0, 0.5, 0.01)
    p = 12 + t
    p[(t > 0.075) & (t < 0.25)] = np.nan  # a 0.19 s hole: frames 1 and 2 (at 10 fps)
    daq = write_daq(tmp_path / "daq.csv", t, {"pressure_kpa": p})
    rig = load_rig(lab["rig"])
    with pytest.raises(RecordingError, match="--fps"):
        assemble_recording(tmp_path / "rec", rig, videos, daq)
    rec = assemble_recording(tmp_path / "rec", rig, videos, daq, fps=10.0)
    rec.close()
    assert rec.cameras[0].frames == "cam0" and rec.frame_count == 5
    np.testing.assert_array_equal(rec.signals.missing_frames, [1, 2])
    np.testing.assert_allclose(rec.signals.pressure_kpa[[0, 3, 4]], 12 + np.array([0, .3, .4]))
    assert any("lack a pressure sample" in w for w in rec.warnings)
    assert len(list((tmp_path / "rec" / "cam2").iterdir())) == 5


def test_resample_refuses_frames_outside_the_samples() -> None:
    from core.data.assemble import DaqSignals

    daq = DaqSignals(np.array([0.0, 1.0, 2.0]), {"pressure_kpa": np.array([1.0, 3.0, 5.0])},
                     {"pressure_kpa": "p"})
    np.testing.assert_allclose(resample(daq, np.array([0.0, 0.5, 2.0]))["pressure_kpa"],
                               [1.0, 2.0, 5.0])
    with pytest.raises(RecordingError, match="cover every frame"):
        resample(daq, np.array([0.5, 2.5]))
    with pytest.raises(RecordingError, match="cover every frame"):  # 2 % of a sample late
        resample(daq, np.array([0.5, 2.02]))


def test_samples_written_to_the_microsecond_cover_frames_at_their_times() -> None:
    """A DAQ sampled at the frame times, its clock written with six decimals (as
    signals.csv is): the last frame, 1/3 us past the last sample, is that sample."""
    from core.data.assemble import DaqSignals

    frame_t = np.arange(110) / 30.0
    t = np.round(frame_t, 6)
    p = 10.0 + np.sin(t)
    daq = DaqSignals(t, {"pressure_kpa": p}, {"pressure_kpa": "p"})
    out = resample(daq, frame_t)["pressure_kpa"]
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, p, atol=1e-6)


@pytest.mark.parametrize(("case", "message", "names"), [
    ("names", "its cameras are cam0, cam1, cam2 but --video names cam0, cam1, left", "rig"),
    ("short", "different numbers of frames", "short.mp4"),
    ("size", "frames are 80x48, but the rig calibrates 64x48", "big.mp4"),
    ("column", "has no column 'Pressure'", "daq.csv"),
    ("cover", "signals must cover every frame", "daq.csv"),
    ("missing video", "no such video file", "nope.mp4"),
    ("unit", "'P_mmHg' as pressure_kpa: 90000 lies outside the plausible range", "daq.csv"),
    ("two cameras only", "a recording has 2 or 3 cameras", "rig4.json"),
])
def test_bad_input_is_named_and_nothing_is_written(lab: dict[str, Path], tmp_path: Path,
                                                   case: str, message: str,
                                                   names: str) -> None:
    rig = load_rig(lab["rig"])
    videos: dict[str, Path] = _videos(lab)
    spec = _spec()
    rig_path = lab["rig"]
    if case == "names":
        videos["left"] = videos.pop("cam2")
    elif case == "short":
        videos = _videos(lab, cam1="short")
    elif case == "size":
        videos = _videos(lab, cam2="big")
    elif case == "column":
        spec = DaqSpec(columns={"pressure_kpa": "Pressure"})
    elif case == "cover":
        spec = _spec(offset_s=0.8)
    elif case == "unit":
        spec = DaqSpec(columns={"pressure_kpa": "P_mmHg"}, scales={"pressure_kpa": 1000.0})
    elif case == "missing video":
        videos["cam0"] = tmp_path / "nope.mp4"
    elif case == "two cameras only":
        rig = Rig(tuple(make_rig(4, seed=1)))
        rig_path = save_rig(tmp_path / "rig4.json", rig.cameras)
        videos["cam3"] = lab["cam0"]
    out = tmp_path / "rec"
    with pytest.raises(RecordingError, match=message) as e:
        assemble_recording(out, rig, videos, lab["daq"], rig_path=rig_path, daq=spec)
    assert names in str(e.value).split(":")[0] and "\n" not in str(e.value)
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name != "rig4.json"] == []


def test_an_existing_recording_needs_overwrite(lab: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "rec"
    rig = load_rig(lab["rig"])
    assemble_recording(out, rig, _videos(lab), lab["daq"], daq=_spec()).close()
    before = (out / "signals.csv").read_bytes()
    with pytest.raises(OutputError, match="already exists"):
        assemble_recording(out, rig, _videos(lab), lab["daq"], daq=_spec(offset_s=0.1))
    assert (out / "signals.csv").read_bytes() == before
    assemble_recording(out, rig, _videos(lab), lab["daq"], daq=_spec(offset_s=0.1),
                       overwrite=True).close()
    assert (out / "signals.csv").read_bytes() != before
    assert load_recording(out).signals.time_s[0] == pytest.approx(0.1)
    assert sorted(p.name for p in out.iterdir())[-2:] == ["recording.json", "signals.csv"]


def test_read_daq_refuses_bad_rows(tmp_path: Path) -> None:
    p = tmp_path / "daq.csv"
    p.write_text("time,pressure_kpa\n0,1\n0.1,x\n")
    with pytest.raises(RecordingError, match="line 3: pressure_kpa 'x' is not a number"):
        read_daq(p, DaqSpec())
    p.write_text("time,pressure_kpa\n0,1\n0,2\n")
    with pytest.raises(RecordingError, match="line 3: time time must increase"):
        read_daq(p, DaqSpec())
    p.write_text("clock,pressure_kpa\n0,1\n1,2\n")
    with pytest.raises(RecordingError, match="--time-column"):
        read_daq(p, DaqSpec())
    d = read_daq(p, DaqSpec(time_column="clock", time_unit="ms"))
    np.testing.assert_allclose(d.time_s, [0.0, 0.001])


def test_frame_timestamps_place_the_frames_on_the_daq_clock(lab: dict[str, Path],
                                                            tmp_path: Path) -> None:
    # a camera clock in ms with jitter (about 25 fps), 200 ms behind the DAQ's
    rng = np.random.default_rng(11)
    stamps_ms = 100.0 + 40.0 * np.arange(8) + rng.uniform(-3, 3, size=8)
    (tmp_path / "frames.csv").write_text(
        "frame,timestamp\n" + "".join(f"{k},{t:.3f}\n" for k, t in enumerate(stamps_ms)))
    rig = load_rig(lab["rig"])
    rec = assemble_recording(tmp_path / "rec", rig, _videos(lab), lab["daq"], daq=_spec(
        offset_s=0.2), frame_times=tmp_path / "frames.csv", frame_times_unit="ms")
    rec.close()
    t = 0.2 + np.round(stamps_ms, 3) / 1000.0
    np.testing.assert_allclose(rec.signals.time_s, t, atol=1e-6)
    np.testing.assert_allclose(rec.signals.pressure_kpa, 0.133322 * (90 + 20 * t), atol=1e-6)
    assert rec.fps == pytest.approx(7 / (t[-1] - t[0]))
    assert rec.metadata["assembled"]["frame_times"] == "frames.csv"
    # one time too few, or an --fps the timestamps contradict: refused, naming the file
    (tmp_path / "seven.csv").write_text("t\n" + "".join(f"{x}\n" for x in stamps_ms[:7]))
    with pytest.raises(RecordingError, match="seven.csv: holds 7 frame times"):
        assemble_recording(tmp_path / "rec2", rig, _videos(lab), lab["daq"], daq=_spec(),
                           frame_times=tmp_path / "seven.csv", frame_times_unit="ms")
    with pytest.raises(RecordingError, match="frames.csv: the frame times span .* --fps says 50"):
        assemble_recording(tmp_path / "rec2", rig, _videos(lab), lab["daq"], daq=_spec(),
                           fps=50.0, frame_times=tmp_path / "frames.csv",
                           frame_times_unit="ms")
    assert not (tmp_path / "rec2").exists()
