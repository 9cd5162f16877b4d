"""Track a recording: load it, initialize, track, compare with the truth, bridge an occlusion.

The smallest complete use of the tracker, on the bundled sample recording (a synthetic
beating heart seen by three calibrated cameras, with its ground truth):

1. load the recording;
2. start a tracking session and run its automatic initialization (it finds the markers,
   builds the heart-wall model from them, identifies its parameters and the noise);
3. withhold every measurement of a range of frames (a total occlusion: nothing is seen, so
   the model's prediction is the estimate);
4. track frame after frame with the physics-based loop;
5. print the errors against the ground truth, as ``heart-tracker track`` writes them to
   ``metrics.json``.

Run it from the repository's root (the first run on a machine compiles the tracker's
kernels, about half a minute)::

    python examples/01_track_a_recording.py
    python examples/01_track_a_recording.py --frames 60 --occlude 100:120
    python examples/01_track_a_recording.py path/to/another/recording
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from core.blas import single_threaded_blas
from core.data import load_recording
from core.data.evaluation import evaluate_so_far
from core.errors import HeartTrackerError
from core.tracking import FrameRange, TrackingSession

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "standard"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", nargs="?", default=SAMPLE, type=Path,
                        help="a recording folder (default: the bundled sample)")
    parser.add_argument("--frames", type=int, default=None,
                        help="frames to track after the initialization (default: to the end)")
    parser.add_argument("--occlude", default="100:180",
                        help="frames A:B (A to B-1) whose measurements are withheld")
    args = parser.parse_args(argv)
    if args.frames is not None and args.frames < 1:
        parser.error(f"--frames must be a positive number of frames, got {args.frames}")
    # The tracker's matrices are small: BLAS on one thread is many times faster for them.
    single_threaded_blas()

    # 1. A recording folder: the calibrated rig, the heart pressure, three videos and,
    #    for a synthetic one, the true marker positions. Bad input raises a
    #    HeartTrackerError whose message says what to fix.
    recording = load_recording(args.recording)
    print(f"{recording.path.name}: {recording.frame_count} frames at {recording.fps:g} fps, "
          f"{recording.camera_count} cameras")

    try:
        # 2. The session is the tracker's one API (the app and the command line drive it
        #    too). The initialization tracks the markers in 2D over the first heartbeats,
        #    then identifies the model: a few seconds.
        session = TrackingSession(recording)
        report = session.start_initialization()
        summary = report.summary()
        print(f"initialized on frames {summary['window_frames']}: {summary['landmarks']} "
              f"landmarks, Young's modulus {summary['params']['E_kpa']:.1f} kPa; tracking "
              f"starts at frame {session.first_tracked_frame}")

        # 3. A total occlusion of frames A..B-1, scheduled before they are tracked: every
        #    measurement of those frames is withheld and the model alone carries the landmarks
        #    through them.
        occlusion = FrameRange.parse(args.occlude)
        session.occlusions.add_total(occlusion)

        # 4. Track: one step per frame. Each step predicts every landmark from the model,
        #    measures the markers near the predictions in the three views, and fuses what
        #    it found with a Kalman filter.
        last = recording.frame_count - 1
        if args.frames is not None:
            last = min(last, session.frame + args.frames)
        times_ms: list[float] = []
        while session.frame < last:
            result = session.step()
            times_ms.append(result.timings_ms["total"])
        print(f"tracked frames {session.first_tracked_frame}..{session.frame}: "
              f"{np.median(times_ms):.2f} ms per frame (median)")

        # 5. The errors against the ground truth, in mm (3D distances), over the frames
        #    processed: the figures of metrics.json and of the app's Metrics tab.
        truth = recording.ground_truth
        if truth is None:
            print("no ground truth in this recording: no errors to print")
            return 0
        m = evaluate_so_far(session.estimates(), truth, session.frame + 1)
        print(f"landmarks matched to true markers: {m['matched_landmarks']} "
              f"({m['false_landmarks']} false)")
        print(f"estimate error:            {m['estimate_error_mm']['mean']:.3f} mm mean")
        print(f"one-step prediction error: "
              f"{m['one_step_prediction_error_mm']['mean']:.3f} mm mean")
        if m["occluded_frames"]:
            print(f"occlusion bridging error:  "
                  f"{m['occlusion_bridging_error_mm']['mean']:.3f} mm mean over "
                  f"{m['occluded_frames']} occluded frames ({occlusion})")
        else:
            print(f"the occlusion {occlusion} lies outside the frames tracked")
        print(f"consistency (truth inside the 3-sigma ellipsoid): "
              f"{m['consistency_3sigma']:.3f}")
    finally:
        recording.close()
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except HeartTrackerError as e:  # one line that says what is wrong, never a traceback
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
