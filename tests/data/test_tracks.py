"""The 3D point-track input: reading CSV and NPZ tracks files, writing CSV, every bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from core.data.tracks import PointTracks, check_window, load_tracks, write_tracks_csv
from core.errors import RecordingError, TrackingError
from core.tracking.occlusion import OcclusionSchedule, PointOcclusion

HEADER = "frame,point,x_mm,y_mm,z_mm"


def _tracks(seed: int = 0, T: int = 30, ids: tuple[int, ...] = (2, 5, 7, 11)) -> PointTracks:
    rng = np.random.default_rng(seed)
    pos = rng.normal(0.0, 5.0, (T, len(ids), 3)) + np.array([0.0, 0.0, 50.0])
    pos[rng.random((T, len(ids))) < 0.2] = np.nan
    pos[0] = rng.normal(0.0, 5.0, (len(ids), 3))  # every point measured at least once
    return PointTracks(pos, np.array(ids), np.arange(T) / 30.0, 30.0)


def _write(tmp_path: Path, text: str, name: str = "tracks.csv", bom: bool = False) -> Path:
    p = tmp_path / name
    p.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode("utf-8"))
    return p


def _rows(frames: int = 3, points: int = 4, time: bool = False) -> list[str]:
    rows = [HEADER + (",time_s" if time else "")]
    for k in range(frames):
        for m in range(points):
            row = f"{k},{m},{m + 0.1 * k:.3f},{-m:.3f},{50 + k:.3f}"
            rows.append(row + (f",{k * 0.04:.3f}" if time else ""))
    return rows


# -------------------------------------------------------------------- reading and writing


@pytest.mark.parametrize("with_time", [True, False])
def test_csv_round_trip_keeps_positions_ids_gaps_and_times(tmp_path: Path, with_time: bool):
    tr = _tracks(seed=1)
    path = write_tracks_csv(tmp_path / "t.csv", tr, with_time=with_time)
    back = load_tracks(path, fps=None if with_time else 30.0)
    np.testing.assert_array_equal(back.point_id, [2, 5, 7, 11])
    np.testing.assert_array_equal(back.measured, tr.measured)
    np.testing.assert_allclose(back.positions, tr.positions, atol=5e-7, equal_nan=True)
    np.testing.assert_allclose(back.time_s, tr.time_s, atol=5e-7)
    assert back.fps == pytest.approx(30.0, rel=1e-6)
    assert back.source == path


def test_writer_never_overwrites_silently(tmp_path: Path):
    path = write_tracks_csv(tmp_path / "t.csv", _tracks())
    before = path.read_bytes()
    with pytest.raises(RecordingError, match="exists already"):
        write_tracks_csv(path, _tracks(seed=3))
    assert path.read_bytes() == before
    write_tracks_csv(path, _tracks(seed=3), overwrite=True)
    assert path.read_bytes() != before


def test_csv_rows_in_any_order_ids_numeric_not_string_sorted(tmp_path: Path):
    rows = [HEADER,
            "1,10,1,1,1", "0,2,0,0,0", "1,2,2,2,2", "0,10,3,3,3",
            "0,9,4,4,4", "0,3,5,5,5", "2,9,6,6,6"]
    tr = load_tracks(_write(tmp_path, "\n".join(rows)), fps=10)
    np.testing.assert_array_equal(tr.point_id, [2, 3, 9, 10])  # 10 after 9, not after 2
    assert tr.frame_count == 3
    assert tr.positions[1, 3, 0] == 1.0 and tr.positions[2, 2, 0] == 6.0
    assert not tr.measured[2, 0]  # point 2 has no row on frame 2: not measured
    np.testing.assert_allclose(tr.time_s, [0.0, 0.1, 0.2])


def test_utf8_bom_blank_lines_and_extra_columns_accepted(tmp_path: Path):
    rows = _rows()
    rows = [rows[0] + ",quality", *(r + ",0.9" for r in rows[1:])]
    rows.insert(3, "")
    tr = load_tracks(_write(tmp_path, "\r\n".join(rows) + "\r\n", bom=True), fps=25)
    assert tr.positions.shape == (3, 4, 3)
    assert np.all(tr.measured)


def test_csv_time_s_gives_fps_and_fills_frames_without_rows(tmp_path: Path):
    rows = [HEADER + ",time_s"]
    for k in (0, 1, 3, 4):  # frame 2 has no row at all (a total occlusion)
        rows += [f"{k},{m},1,2,3,{0.1 + 0.05 * k:.2f}" for m in range(4)]
    tr = load_tracks(_write(tmp_path, "\n".join(rows)))
    assert tr.fps == pytest.approx(20.0)
    np.testing.assert_allclose(tr.time_s, [0.1, 0.15, 0.2, 0.25, 0.3])
    assert not tr.measured[2].any()


def test_fps_only_gives_equally_spaced_times(tmp_path: Path):
    tr = load_tracks(_write(tmp_path, "\n".join(_rows())), fps=25.0)
    np.testing.assert_allclose(tr.time_s, [0.0, 0.04, 0.08])


def test_npz_with_nan_gaps_ids_and_time(tmp_path: Path):
    rng = np.random.default_rng(4)
    pos = rng.normal(size=(6, 5, 3))
    pos[2, 1] = np.nan
    ids = np.array([40, 3, 8, 1, 5])
    np.savez(tmp_path / "t.npz", positions=pos, point_id=ids, time_s=np.arange(6) * 0.02)
    tr = load_tracks(tmp_path / "t.npz")
    np.testing.assert_array_equal(tr.point_id, [1, 3, 5, 8, 40])
    order = np.argsort(ids)
    np.testing.assert_array_equal(tr.positions, pos[:, order])
    assert not tr.measured[2, tr.column_of(3)]
    assert tr.fps == pytest.approx(50.0)


def test_window_keeps_ids_times_and_frame_rate():
    tr = _tracks(seed=2)
    w = tr.window(5, 12)
    np.testing.assert_array_equal(w.positions, tr.positions[5:12])
    np.testing.assert_array_equal(w.time_s, tr.time_s[5:12])
    np.testing.assert_array_equal(w.point_id, tr.point_id)
    assert w.fps == tr.fps
    with pytest.raises(ValueError, match="outside the 30 frames"):
        tr.window(20, 31)


def test_npz_default_ids_and_fps(tmp_path: Path):
    np.savez(tmp_path / "t.npz", positions=np.ones((3, 4, 3)))
    tr = load_tracks(tmp_path / "t.npz", fps=30)
    np.testing.assert_array_equal(tr.point_id, np.arange(4))
    assert tr.positions.dtype == np.float64 and not tr.positions.flags.writeable


def test_phantom_sample_reads_as_four_points_750_frames():
    path = Path(__file__).resolve().parents[2] / "sample_data" / "phantom" / "tracks.csv"
    tr = load_tracks(path, fps=25.0)
    assert tr.positions.shape == (750, 4, 3)
    np.testing.assert_array_equal(tr.point_id, [0, 1, 2, 3])
    assert np.all(tr.measured)
    assert (path.parent / "LICENSE").is_file()
    # depth of every point about 49-58 mm from the cameras
    assert 45.0 < np.nanmin(tr.positions[..., 2]) < np.nanmax(tr.positions[..., 2]) < 60.0


# -------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("lines", "fps", "match"),
    [
        ([HEADER, "0,0,1,2,3", "0,1,1,2,3", "0,0,4,5,6"], 25,
         r"line 4: frame 0, point 0 appears twice \(first on line 2\)"),
        ([HEADER, "0,0,1,abc,3"], 25, "line 2: y_mm is 'abc', not a number"),
        ([HEADER, "0,0,1,,3"], 25, "line 2: y_mm is an empty field, not a number"),
        ([HEADER, "0,0,1,2,nan"], 25, "line 2: z_mm is 'nan', not a finite number"),
        ([HEADER, "0,0,inf,2,3"], 25, "line 2: x_mm is 'inf', not a finite number"),
        ([HEADER, "0,0,1,2,3", "-1,1,1,2,3"], 25, "line 3: frame is -1; frames start at 0"),
        ([HEADER, "0,0,1,2,3", "1.5,1,1,2,3"], 25, "line 3: frame is '1.5', not a whole number"),
        ([HEADER, "x,0,1,2,3"], 25, "line 2: frame is 'x', not a whole number"),
        ([HEADER, "0,1.2,1,2,3"], 25, "line 2: point is '1.2', not a whole number"),
        ([HEADER, "0,-3,1,2,3"], 25, "line 2: point is -3"),
        ([HEADER, "0,0,1,2"], 25, "line 2: 4 fields, the header has 5"),
        (["frame,point,x_mm,y_mm", "0,0,1,2"], 25, "header lacks column.*z_mm"),
        ([HEADER + ",x_mm", "0,0,1,2,3,4"], 25, "x_mm appear more than once"),
        ([HEADER], 25, "no rows after the header"),
        ([], 25, "empty; expected a header"),
        ([HEADER, *(f"{k},{m},1,2,3" for k in range(2) for m in range(3))], 25,
         r"3 point\(s\) \(ids 0, 1, 2\); a tracks file needs at least 4 points"),
        (_rows(), None, "no time_s in the file and no frame rate given"),
        ([HEADER + ",time_s", "0,0,1,2,3,0.1", "1,0,1,2,3,0.1", *(f"0,{m},1,2,3,0.1"
                                                                   for m in range(1, 4))],
         None, "line 3: time_s must increase with the frame; frame 1"),
        ([HEADER + ",time_s", "0,0,1,2,3,0.1", "0,1,1,2,3,0.2"], None,
         "line 3: time_s 0.2 differs from 0.1 on line 2 of the same frame 0"),
        ([HEADER + ",time_s", *(f"{k},{m},1,2,3,{k * 0.1}" for k in range(3) for m in range(4))],
         25, "time_s gives 10 frames per second, the given frame rate is 25"),
        ([HEADER + ",time_s", "0,0,1,2,3,abc"], None, "line 2: time_s is 'abc', not a number"),
    ],
)
def test_bad_csv_one_line_naming_file_and_row(tmp_path: Path, lines, fps, match):
    path = _write(tmp_path, "\n".join(lines))
    with pytest.raises(RecordingError, match=match) as info:
        load_tracks(path, fps=fps)
    message = str(info.value)
    assert message.startswith(str(path)) and "\n" not in message


def test_bad_file_kinds(tmp_path: Path):
    with pytest.raises(RecordingError, match="no such tracks file"):
        load_tracks(tmp_path / "none.csv", fps=25)
    with pytest.raises(RecordingError, match="must end in .csv or .npz"):
        load_tracks(_write(tmp_path, "x", name="t.txt"), fps=25)
    (tmp_path / "bin.csv").write_bytes(b"\xff\xfe\x00frame")
    with pytest.raises(RecordingError, match="not UTF-8 text"):
        load_tracks(tmp_path / "bin.csv", fps=25)
    with pytest.raises(RecordingError, match="frame rate must be a positive number"):
        load_tracks(_write(tmp_path, "\n".join(_rows())), fps=0.0)


def _npz(tmp_path: Path, **arrays) -> Path:
    path = tmp_path / "t.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: {"pos": np.ones((3, 4, 3))}, "no 'positions' array"),
        (lambda: {"positions": np.ones((3, 4))}, r"numeric \(T, M, 3\) array"),
        (lambda: {"positions": np.full((3, 4, 3), "a")}, r"numeric \(T, M, 3\) array"),
        (lambda: {"positions": np.ones((3, 3, 3))}, "at least 4 points"),
        (lambda: {"positions": np.where(np.arange(36).reshape(3, 4, 3) == 7, np.inf, 1.0)},
         r"positions\[0, 2\] is infinite"),
        (lambda: {"positions": np.where(np.arange(36).reshape(3, 4, 3) == 7, np.nan, 1.0)},
         r"positions\[0, 2\] is NaN in some coordinates only"),
        (lambda: {"positions": np.where(np.arange(36).reshape(3, 4, 3) % 12 < 3, np.nan, 1.0)},
         r"point\(s\) 0 are never measured"),
        (lambda: {"positions": np.ones((3, 4, 3)), "point_id": np.array([0, 1, 1, 2])},
         "point_id 1 appears more than once"),
        (lambda: {"positions": np.ones((3, 4, 3)), "point_id": np.array([0.0, 1, 2, 3])},
         "point_id must be 4 integers"),
        (lambda: {"positions": np.ones((3, 4, 3)), "point_id": np.array([0, -1, 2, 3])},
         "point_id -1 is negative"),
        (lambda: {"positions": np.ones((3, 4, 3)), "time_s": np.array([0.0, 0.1])},
         "time_s must be 3 numbers"),
        (lambda: {"positions": np.ones((3, 4, 3)), "time_s": np.array([0.0, 0.2, 0.1])},
         "time_s must increase from frame to frame; frame 2"),
        (lambda: {"positions": np.ones((3, 4, 3)), "time_s": np.array([0.0, np.nan, 0.1])},
         r"time_s\[1\] is not a finite number"),
        (lambda: {"positions": np.ones((3, 4, 3))}, "no time_s in the file and no frame rate"),
    ],
)
def test_bad_npz(tmp_path: Path, make, match):
    path = _npz(tmp_path, **make())
    with pytest.raises(RecordingError, match=match) as info:
        load_tracks(path)
    assert str(info.value).startswith(str(path))


def test_npz_with_object_array_is_refused_not_unpickled(tmp_path: Path):
    path = tmp_path / "t.npz"
    np.savez(path, positions=np.array([object(), 1], dtype=object))
    with pytest.raises(RecordingError, match="plain NPZ"):
        load_tracks(path, fps=25)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(RecordingError, match="junk.npz"):
        load_tracks(tmp_path / "junk.npz", fps=25)


# -------------------------------------------------------------------- windows and occlusions


def test_check_window_passes_and_refuses_a_rarely_measured_point(tmp_path: Path):
    pos = np.ones((100, 4, 3))
    pos[10:60, 2] = np.nan  # point 2 (id 7) on 10 of the 60 frames 0..59
    tr = PointTracks(pos, np.array([1, 4, 7, 9]), np.arange(100) / 25, 25.0, tmp_path / "t.csv")
    share = check_window(tr, 0, 60, 0.1)
    np.testing.assert_allclose(share, [1, 1, 10 / 60, 1])
    with pytest.raises(RecordingError, match=r"point 7 is measured on 10 of the 60 frames of "
                                             r"the window 0:60, fewer than the 50%"):
        check_window(tr, 0, 60, 0.5)
    check_window(tr, 60, 100, 1.0)
    with pytest.raises(RecordingError, match="window 90:120 does not lie inside the 100 frames"):
        check_window(tr, 90, 120, 0.5)


@pytest.mark.parametrize(
    ("text", "ids", "start", "stop"),
    [("3@600:700", (3,), 600, 700), ("0,2@100:180", (0, 2), 100, 180),
     (" 1, 4 @ 5:6 ", (1, 4), 5, 6)],
)
def test_point_occlusion_parse(text: str, ids, start: int, stop: int):
    occ = PointOcclusion.parse(text)
    assert occ.point_ids == ids and (occ.frames.start, occ.frames.stop) == (start, stop)
    schedule = OcclusionSchedule()
    occ.add_to(schedule)
    assert all(schedule.landmark_blocked(i, start) for i in ids)
    assert not any(schedule.landmark_blocked(i, stop) for i in ids)
    assert PointOcclusion.parse(str(occ)) == occ


@pytest.mark.parametrize("text", ["3", "3@", "@1:5", "a@1:5", "3@5:2", "3@1-5", "1,1@1:5",
                                  "-1@1:5", "3@a:b"])
def test_point_occlusion_bad_syntax(text: str):
    with pytest.raises(TrackingError, match="occlusion"):
        PointOcclusion.parse(text)


def test_point_occlusion_naming_a_missing_point_names_the_file(tmp_path: Path):
    path = write_tracks_csv(tmp_path / "t.csv", _tracks())
    tr = load_tracks(path)
    occ = PointOcclusion.parse("5,6@10:20")
    with pytest.raises(RecordingError, match=r"t.csv: --occlude-points 5,6@10:20 names "
                                             r"point\(s\) 6, which the file does not have; "
                                             r"its points are 2, 5, 7, 11"):
        tr.require_points(occ.point_ids, what=f"--occlude-points {occ}")
    tr.require_points(PointOcclusion.parse("2,11@0:5").point_ids, what="x")
