"""``heart-tracker rig import|export`` and ``assemble`` on the command line: a synthetic
recording taken apart into a lab's files (its rig through anipose, its videos, its pressure
as a DAQ file) and put together again; bad input ends in one line and exit status 2."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from core.data import load_recording
from core.data.output import STAGE_PREFIX
from core.data.rig import load_rig
from core.data.synth import write_scenario
from tests.data.test_rig import FIXTURE, assert_same_cameras


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 4-frame synthetic recording."""
    return write_scenario(tmp_path_factory.mktemp("synth") / "rec", "standard", 0,
                          frame_count=4)


def error_line(capsys: pytest.CaptureFixture[str], *needles: str) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.strip().splitlines() if ln]
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith("heart-tracker: error: ") and STAGE_PREFIX not in line, line
    for n in needles:
        assert n in line, (n, line)
    return line


def test_synthetic_recording_apart_and_together_again(synthetic: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    src = load_recording(synthetic)
    src.close()  # its calibration and signals stay; frames are read again below
    # the rig through another tool's file and back
    assert main(["rig", "import", str(synthetic / "recording.json"), "--out",
                 str(tmp_path / "rig0.json")]) == 0
    assert main(["rig", "export", str(tmp_path / "rig0.json"), "--to", "anipose", "--out",
                 str(tmp_path / "calibration.toml")]) == 0
    assert main(["rig", "import", str(tmp_path / "calibration.toml"), "--out",
                 str(tmp_path / "rig.json")]) == 0
    assert_same_cameras(load_rig(tmp_path / "rig.json").cameras, src.cameras, tol=1e-9)
    # the DAQ: its own clock 3 s ahead of the cameras', 600 Hz, pressure in mmHg
    t = 2.9 + np.arange(240) / 600.0
    p = np.interp(t - 3.0, np.arange(4) / 30.0, src.signals.pressure_kpa)
    (tmp_path / "daq.csv").write_text("t,p_mmHg\n" + "".join(
        f"{a:.9f},{b / 0.133322:.9f}\n" for a, b in zip(t, p, strict=True)))
    capsys.readouterr()
    args = ["assemble", "--rig", str(tmp_path / "rig.json"), "--signals",
            str(tmp_path / "daq.csv"), "--column", "pressure_kpa=p_mmHg",
            "--scale", "pressure_kpa=0.133322", "--offset-s", "3", "--out",
            str(tmp_path / "rec")]
    for i in range(3):
        args += ["--video", f"cam{i}={synthetic / f'cam{i}.mp4'}"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "frames      4 at 30 fps" in out and "pressure    " in out
    rec = load_recording(tmp_path / "rec")
    try:
        assert_same_cameras(rec.cameras, src.cameras, tol=1e-9)
        np.testing.assert_allclose(rec.signals.time_s, 3.0 + src.signals.time_s, atol=2e-6)
        # the synthetic pressure, sampled at 600 Hz and interpolated back onto the frames
        np.testing.assert_allclose(rec.signals.pressure_kpa, src.signals.pressure_kpa,
                                   atol=2e-6)
        src = load_recording(synthetic)
        for k in (0, 3):
            for c in range(3):
                np.testing.assert_array_equal(rec.image(c, k), src.image(c, k))
        src.close()
        assert rec.markers == src.markers
    finally:
        rec.close()
    assert main(["info", str(tmp_path / "rec")]) == 0


def test_rig_import_options_and_export_to_opencv(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    rig = tmp_path / "rig.json"
    # --cameras picks after renaming
    assert main(["rig", "import", str(FIXTURE), "--names", "a,b,c,d", "--cameras", "b,a,d",
                 "--out", str(rig)]) == 0
    r = load_rig(rig)
    assert r.names == ("b", "a", "d")
    assert "the world frame of the anipose calibration" in (r.world_frame or "")
    yml = tmp_path / "rig.yml"
    assert main(["rig", "export", str(rig), "--to", "opencv", "--out", str(yml)]) == 0
    assert "K3" in yml.read_text() and "R13" in yml.read_text()
    back = tmp_path / "back.json"
    assert main(["rig", "import", str(yml), "--out", str(back)]) == 0
    assert_same_cameras(load_rig(back).cameras, r.cameras, tol=1e-9)


@pytest.mark.parametrize(("argv", "needles"), [
    (["rig", "import", "{tmp}/bad.toml", "--out", "{tmp}/r.json"], ["bad.toml", "TOML"]),
    (["rig", "import", "{tmp}/bad.yml", "--out", "{tmp}/r.json"], ["bad.yml", "FileStorage"]),
    (["rig", "import", "{tmp}/bad.json", "--out", "{tmp}/r.json"], ["bad.json", "JSON"]),
    (["rig", "import", "{fixture}", "--out", "{tmp}/exists.json"], ["exists.json",
                                                                  "--overwrite"]),
    (["rig", "import", "{fixture}", "--size", "64", "--out", "{tmp}/r.json"], ["WIDTHxHEIGHT"]),
    (["rig", "export", "{tmp}/bad.json", "--to", "anipose", "--out", "{tmp}/x.toml"],
     ["bad.json"]),
    (["rig", "export", "{tmp}/good.json", "--to", "opencv", "--out", "{tmp}/x.txt"],
     ["x.txt", ".yml"]),
])
def test_rig_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   argv: list[str], needles: list[str]) -> None:
    (tmp_path / "bad.toml").write_text("[cam_0\n")
    (tmp_path / "bad.yml").write_text("%YAML:1.0\n---\nK1: [1, 2\n")
    (tmp_path / "bad.json").write_text('{"format": "heart-rig",')
    (tmp_path / "exists.json").write_text("{}")
    assert main(["rig", "import", str(FIXTURE), "--out", str(tmp_path / "good.json")]) == 0
    capsys.readouterr()
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = [a.format(tmp=tmp_path, fixture=FIXTURE) for a in argv]
    assert main(argv) == 2
    error_line(capsys, *needles)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_assemble_bad_input_is_one_line(synthetic: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["rig", "import", str(synthetic / "recording.json"), "--out",
                 str(tmp_path / "rig.json")]) == 0
    shutil.copy(synthetic / "signals.csv", tmp_path / "daq.csv")
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "notes.txt").write_text("mine")
    base = ["assemble", "--rig", str(tmp_path / "rig.json"), "--signals",
            str(tmp_path / "daq.csv")]
    videos = [f"--video=cam{i}={synthetic / f'cam{i}.mp4'}" for i in range(3)]
    cases = [
        (videos + ["--out", str(tmp_path / "rec")], ["rec", "--overwrite"]),
        (videos[:2] + ["--out", str(tmp_path / "new")], ["rig.json", "--video names cam0, cam1"]),
        (videos + ["--column", "ecg_mv=ECG", "--out", str(tmp_path / "new")],
         ["daq.csv", "no column 'ECG'"]),
        (videos + ["--offset-s", "-1", "--out", str(tmp_path / "new")],
         ["daq.csv", "cover every frame"]),
        (videos + ["--video", "cam0=x.mp4", "--out", str(tmp_path / "new")], ["--video", "twice"]),
        (videos + ["--marker-hsv-min", "200,0,0", "--out", str(tmp_path / "new")],
         ["--marker-hsv-min"]),
    ]
    before = sorted(p.name for p in tmp_path.rglob("*"))
    for argv, needles in cases:
        assert main(base + argv) == 2, argv
        error_line(capsys, *needles)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before
    meta = json.loads((synthetic / "recording.json").read_text())
    assert meta["format"] == "heart-recording"  # the source is untouched


def test_single_camera_files_with_poses_make_one_rig(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]
                                                    ) -> None:
    from core.data.rig import Rig
    from core.data.rig_formats import export_rig
    from tests.data.test_rig import make_rig

    cams = make_rig(3, seed=21)
    files = [str(export_rig(Rig((c,)), tmp_path / f"{c.name}.yml", "opencv")) for c in cams]
    assert main(["rig", "import", *files, "--out", str(tmp_path / "rig.json")]) == 0
    capsys.readouterr()
    assert_same_cameras(load_rig(tmp_path / "rig.json").cameras, cams, tol=1e-9)
    # without their poses, three single-camera files are three cameras at one place
    (tmp_path / "a.yml").write_text(
        (tmp_path / "cam0.yml").read_text().split("R: !!opencv-matrix")[0])
    (tmp_path / "b.yml").write_text(
        (tmp_path / "cam1.yml").read_text().split("R: !!opencv-matrix")[0].replace(
            "cam1", "b"))
    assert main(["rig", "import", str(tmp_path / "a.yml"), str(tmp_path / "b.yml"), "--out",
                 str(tmp_path / "rig2.json")]) == 2
    error_line(capsys, "b.yml", "'cam0' and 'b' sit at the same place")
    assert not (tmp_path / "rig2.json").exists()
