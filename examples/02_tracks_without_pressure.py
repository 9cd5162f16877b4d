"""Track 3D point tracks without a pressure signal: bridge a point from its neighbours.

Most laboratories share heart motion as a few surface points tracked in 3D, with no pressure
catheter. The tracker then drives its model by a latent load, a heartbeat whose shape, phase
and rate it estimates from the motion itself. On the bundled beating-heart phantom (four
points, 750 frames; its source states no frame rate, 25 fps assumed):

1. load the tracks file (CSV: frame, point, x_mm, y_mm, z_mm);
2. start a point-track session and initialize it on the first frames (the beat period, the
   load's shape, the patch model of the points, the noise: all from the motion);
3. withhold one point (point 3) over a range of frames, the others stay measured;
4. track frame after frame with the same loop as a camera recording;
5. print how far the estimate of the withheld point lies from its own measurements (which
   the tracker never saw there), beside holding its last measured position.

Run it from the repository's root::

    python examples/02_tracks_without_pressure.py
    python examples/02_tracks_without_pressure.py --init 0:300 --withhold 3@300:400
    python examples/02_tracks_without_pressure.py path/to/tracks.csv --fps 30
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from core.blas import single_threaded_blas
from core.data.tracks import load_tracks
from core.errors import HeartTrackerError
from core.tracking.config import TrackingConfig
from core.tracking.occlusion import PointOcclusion
from core.tracking.tracks_session import PointTrackSession

PHANTOM = Path(__file__).resolve().parents[1] / "sample_data" / "phantom" / "tracks.csv"


def _frames(text: str) -> tuple[int, int]:
    try:
        a, b = (int(p) for p in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: write A:B (frames A..B-1)") from None
    return a, b


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tracks", nargs="?", default=PHANTOM, type=Path,
                        help="a tracks file, CSV or NPZ (default: the bundled phantom)")
    parser.add_argument("--fps", type=float, default=25.0,
                        help="frame rate, frames/s, where the file has no time_s (default 25)")
    parser.add_argument("--init", type=_frames, default=(0, 600),
                        help="the initialization frames A:B (default 0:600)")
    parser.add_argument("--withhold", default="3@600:700",
                        help="points withheld over frames, IDS@A:B (default 3@600:700)")
    args = parser.parse_args(argv)
    single_threaded_blas()  # the tracker's matrices are small: one BLAS thread is faster

    # 1. The tracks: (T, M, 3) positions in mm, NaN where a point was not measured. A bad
    #    file raises a HeartTrackerError naming the file, the line and what is wrong.
    tracks = load_tracks(args.tracks, fps=args.fps)
    print(f"{tracks.source.name if tracks.source else 'tracks'}: {tracks.frame_count} frames, "
          f"points {', '.join(str(i) for i in tracks.point_id)}")
    withheld = PointOcclusion.parse(args.withhold)
    tracks.require_points(withheld.point_ids, what=f"--withhold {withheld}")

    # 2. No pressure: the session identifies a latent load from the motion. The landmarks
    #    are the file's points (their ids stay the file's).
    session = PointTrackSession(tracks, TrackingConfig(init_frames=args.init))
    report = session.start_initialization()
    load = report.identification["latent_load"]
    print(f"initialized on frames {report.window[0]}..{report.window[1] - 1}: beat period "
          f"{load['beat_period_frames']:.1f} frames ({load['rate_bpm']:.0f} beats/min at "
          f"{tracks.fps:g} fps)")

    # 3. Withhold the point(s): from now on their measurements are not given to the filter.
    session.occlude_points(withheld)

    # 4. Track to the end: each step predicts every point from the model and the load,
    #    then fuses the measurements it is given.
    session.run()

    # 5. The withheld point's estimate against its own measurements, and holding instead.
    est = session.estimates()
    Y = np.asarray(tracks.positions)
    a, b = withheld.frames.start, withheld.frames.stop
    for pid in withheld.point_ids:
        m = tracks.column_of(pid)
        bridged = np.linalg.norm(est.estimate[a:b, m] - Y[a:b, m], axis=1)
        held = np.linalg.norm(Y[a - 1, m] - Y[a:b, m], axis=1)
        print(f"point {pid} withheld on frames {a}..{b - 1}: estimate error "
              f"{np.nanmean(bridged):.3f} mm mean; holding its last position: "
              f"{np.nanmean(held):.3f} mm")
    seen = est.phase == 1
    one = np.linalg.norm(est.prediction[seen] - Y[seen], axis=2)
    print(f"one-step prediction error:  {np.nanmean(one):.3f} mm mean over the tracked frames")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except HeartTrackerError as e:  # one line that says what is wrong, never a traceback
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
