"""The phantom conversion: MATLAB (3 M, T) ``measures`` into a tracks CSV, licence beside it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from core.data.tracks import load_tracks
from tests.benchmark_kit import load_benchmark

cp = load_benchmark("convert_phantom")


def test_rows_are_points_xyz_and_columns_frames(tmp_path: Path):
    rng = np.random.default_rng(0)
    measures = rng.normal(0, 5, (15, 40))  # 5 points, 40 frames
    src = tmp_path / "src"
    src.mkdir()
    scipy.io.savemat(src / "m.mat", {"measures": measures})
    (src / "LICENSE").write_text("licence text\n")
    out = tmp_path / "out" / "tracks.csv"
    assert cp.main([str(src / "m.mat"), "--out", str(out)]) == 0
    tr = load_tracks(out, fps=25)
    assert tr.positions.shape == (40, 5, 3)
    # point p's x, y, z are rows 3p, 3p+1, 3p+2; frame k is column k
    np.testing.assert_allclose(tr.positions[7, 2], measures[6:9, 7], atol=5e-7)
    np.testing.assert_allclose(tr.positions[:, 4, 1], measures[13], atol=5e-7)
    assert (out.parent / "LICENSE").read_text() == "licence text\n"
    assert "time_s" not in out.read_text().splitlines()[0]
    before = out.read_bytes()
    assert cp.main([str(src / "m.mat"), "--out", str(out)]) == 2  # never overwritten silently
    assert out.read_bytes() == before


@pytest.mark.parametrize(("arrays", "match"), [({"other": np.ones((12, 5))}, "no variable"),
                                               ({"measures": np.ones((11, 5))}, r"\(3 M, T\)")])
def test_bad_source(tmp_path: Path, arrays, match, capsys: pytest.CaptureFixture[str]):
    scipy.io.savemat(tmp_path / "m.mat", arrays)
    assert cp.main([str(tmp_path / "m.mat"), "--out", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    with pytest.raises(Exception, match=match):
        cp.measures_to_tracks(cp.read_measures(tmp_path / "m.mat"), tmp_path / "m.mat")
    assert not (tmp_path / "t.csv").exists()


def test_bundled_sample_point_3_inside_the_triangle_of_the_others():
    """The sample's point 3 lies inside the triangle of points 0-2 on every frame."""
    sample = Path(__file__).resolve().parents[2] / "sample_data" / "phantom" / "tracks.csv"
    tr = load_tracks(sample, fps=25)
    P = np.asarray(tr.positions)
    E = np.stack([P[:, 0] - P[:, 2], P[:, 1] - P[:, 2]], axis=2)  # (T, 3, 2)
    for k in range(tr.frame_count):
        lam = np.linalg.lstsq(E[k], P[k, 3] - P[k, 2], rcond=None)[0]
        assert np.all(lam > 0.2) and lam.sum() < 0.8, k
