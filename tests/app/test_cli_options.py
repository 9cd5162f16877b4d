"""``heart-tracker track``'s options are generated from :class:`TrackingConfig`: one per field,
documented with its unit, range and default; a value out of range is one line, exit 2; every
configuration dataclass raises the one :class:`ConfigError`."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

import core.experiments.tracking_run as experiment
from app.cli import build_parser, config_from_args, main
from core.config_fields import Setting, check_value, field_docs, field_setting, setting_of
from core.data.synth import write_scenario
from core.data.synth.config import RigConfig, ScenarioConfig
from core.errors import ConfigError, HeartTrackerError, TrackingError
from core.estimation.kalman import FilterConfig
from core.experiments.paper_sim import PaperSimConfig
from core.tracking.config import HORIZON_MAX_FRAMES, TrackingConfig

FIELDS = [f.name for f in dataclasses.fields(TrackingConfig)]
DIMENSIONLESS = {"min_track_coverage", "gate_probability"}
"""Numeric fields without a unit (a share, a probability)."""


def option(name: str) -> str:
    return "--" + name.replace("_", "-")


def track_help() -> str:
    sub = build_parser()._subparsers._group_actions[0].choices["track"]  # type: ignore[union-attr]
    return " ".join(sub.format_help().split())  # one line: wrapping does not split words


def option_help(name: str) -> str:
    """The help of one generated option, from the parser itself (not the wrapped text)."""
    sub = build_parser()._subparsers._group_actions[0].choices["track"]  # type: ignore[union-attr]
    for action in sub._actions:
        if option(name) in action.option_strings:
            return str(action.help).replace("%%", "%")
    raise AssertionError(f"no option {option(name)}")


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_scenario(tmp_path_factory.mktemp("rec") / "rec", "standard", 0, frame_count=3)


class Captured(Exception):
    """Raised by the stand-in run with what ``track`` would have run."""

    def __init__(self, config: TrackingConfig, occlusions: Any) -> None:
        super().__init__("captured")
        self.config = config
        self.occlusions = list(occlusions)


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls: list[int] = []

    def run(rec: Any, config: TrackingConfig, *, occlusions: Any = (), progress: Any = None
            ) -> None:
        calls.append(1)
        raise Captured(config, occlusions)

    monkeypatch.setattr(experiment, "run_recording", run)
    return calls


def test_every_field_has_an_option_with_its_docstring() -> None:
    text = track_help()
    docs = field_docs(TrackingConfig)
    for name in FIELDS:
        assert option(name) in text, name
        assert name in docs, f"{name} has no docstring"
        first = docs[name].replace("``", "").split()[:4]
        assert " ".join(first) in " ".join(option_help(name).split()), name


def test_every_numeric_option_says_its_unit_range_and_default() -> None:
    types = {f.name: f.type for f in dataclasses.fields(TrackingConfig)}
    for f in dataclasses.fields(TrackingConfig):
        st, help_text = setting_of(f), option_help(f.name)
        numeric = any(t in str(types[f.name]) for t in ("int", "float"))
        if not numeric:
            continue
        assert st.unit or f.name in DIMENSIONLESS, f"{f.name} has no unit"
        if st.unit:
            assert st.unit in help_text, (f.name, help_text)
        assert st.describe() in help_text, (f.name, help_text)
        default = "none" if f.default is None else str(f.default).replace(", ", ":")
        default = default.strip("()")
        assert f"default {default}" in help_text, (f.name, help_text)
    assert "0..60 frames" in option_help("horizon")
    assert "mm^2" in option_help("measurement_noise_mm2")


def test_help_runs_and_exits_zero(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["track", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--gate-probability" in out and "--no-carrier-motion" in out


@pytest.mark.parametrize(("args", "needle"), [
    (["--horizon", str(HORIZON_MAX_FRAMES + 1)], "--horizon must lie in 0..60 frames, got 61"),
    (["--horizon", "-1"], "--horizon must lie in 0..60 frames"),
    (["--gate-probability", "1"], "--gate-probability must lie in (0, 1), got 1.0"),
    (["--init-beats", "0"], "--init-beats must lie in 1..20 heartbeats"),
    (["--window-sigmas", "nan"], "--window-sigmas must be a finite number"),
    (["--pixel-sigma-px", "1e999"], "--pixel-sigma-px must be a finite number"),
    (["--join-after-frames", "1"], "--join-after-frames must lie in 2..10000 frames"),
    (["--reduced-order", "0"], "--reduced-order must lie in 1..1000 states"),
    (["--init-frames", "9:3"], "--init-frames must be [start, stop)"),
    (["--init-frames=-2:3"], "--init-frames must be >= 0 frames"),
    (["--measurement-noise-mm2", "-0.5"], "--measurement-noise-mm2 must lie in 0..100 mm^2"),
    (["--horizon", "two"], "argument --horizon: 'two' is not an integer"),
    (["--init-frames", "5"], "write it as A:B"),
    (["--pressure-hold", "start"], "argument --pressure-hold: invalid choice"),
])
def test_a_bad_value_is_one_line_and_exit_2_before_any_work(
        args: list[str], needle: str, recording: Path, captured: list[int], tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["track", str(recording), "--out", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("heart-tracker: error: "), err
    assert needle in err[0], err
    assert captured == [] and not (tmp_path / "out").exists()


def test_options_reach_the_configuration_and_the_rest_stays_default() -> None:
    parser = build_parser()
    args = parser.parse_args(["track", "rec", "--out", "o", "--horizon", "5",
                              "--no-carrier-motion", "--pressure-hold", "end",
                              "--init-frames", "0:30", "--reduced-order", "none",
                              "--measurement-noise-mm2", "0.02", "--gate-probability", "0.99"])
    cfg = config_from_args(TrackingConfig, args)
    assert cfg == TrackingConfig(horizon=5, carrier_motion=False, pressure_hold="end",
                                 init_frames=(0, 30), reduced_order=None,
                                 measurement_noise_mm2=0.02, gate_probability=0.99)
    assert config_from_args(TrackingConfig, parser.parse_args(
        ["track", "rec", "--out", "o"])) == TrackingConfig()


def test_the_existing_option_names_still_work(recording: Path, captured: list[int],
                                              tmp_path: Path) -> None:
    with pytest.raises(Captured) as got:
        main(["track", str(recording), "--out", str(tmp_path / "o"), "--horizon", "3",
              "--occlude", "1:2", "--overwrite"])
    assert got.value.config.horizon == 3
    assert [str(r) for r in got.value.occlusions] == ["1:2"]


def test_the_horizon_bound_has_one_home(recording: Path) -> None:
    from core.data import load_recording
    from core.tracking.session import TrackingSession

    assert field_setting(TrackingConfig, "horizon").high == HORIZON_MAX_FRAMES
    TrackingConfig(horizon=HORIZON_MAX_FRAMES)
    with pytest.raises(ConfigError, match="horizon"):
        TrackingConfig(horizon=HORIZON_MAX_FRAMES + 1)
    rec = load_recording(recording)
    try:
        session = TrackingSession(rec, TrackingConfig())
        session.set_horizon(HORIZON_MAX_FRAMES)
        with pytest.raises(TrackingError, match=f"between 0 and {HORIZON_MAX_FRAMES}"):
            session.set_horizon(HORIZON_MAX_FRAMES + 1)
    finally:
        rec.close()


@pytest.mark.parametrize("make", [
    lambda: TrackingConfig(horizon=61),
    lambda: TrackingConfig(wall_thickness_mm=math.inf),
    lambda: TrackingConfig(two_view_fallback="yes"),  # type: ignore[arg-type]
    lambda: TrackingConfig(init_beats=2.5),  # type: ignore[arg-type]
    lambda: FilterConfig(convergence_tol=0.0),
    lambda: RigConfig(camera_count=4),
    lambda: ScenarioConfig(name="x", fps=0.0),
    lambda: PaperSimConfig(dt_s=0.0),
], ids=["range", "infinite", "bool", "int", "filter", "rig", "scenario", "paper_sim"])
def test_every_configuration_raises_the_one_config_error(make: Any) -> None:
    with pytest.raises(ConfigError) as e:
        make()
    assert isinstance(e.value, HeartTrackerError) and isinstance(e.value, ValueError)
    assert "\n" not in str(e.value)


def test_settings_describe_their_ranges() -> None:
    assert Setting("frames", 0, 60).describe() == "0..60 frames"
    assert Setting("", 0.0, 1.0, low_open=True).describe() == "(0, 1]"
    assert Setting("mm", 0.0, None, low_open=True).describe() == "> 0 mm"
    assert not Setting("mm", 0.0, 1.0, high_open=True).contains(1.0)
    assert Setting("mm", 0.0, 1.0).contains(1.0)
    assert not Setting().contains(math.nan)
    with pytest.raises(ConfigError, match="is not an option"):
        check_value(TrackingConfig, "no_such_field", 1)
