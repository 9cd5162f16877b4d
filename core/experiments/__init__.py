"""core.experiments: the paper's experiments, reproduced.

- :mod:`~core.experiments.paper_sim`: the simulation of Section 7.1 (Table 1, Fig. 7): the
  exact physical model of a cap of heart wall, its Kalman filter against ARX(9) and the raw
  measurements. It uses only the model and the estimation rooms.
- :mod:`~core.experiments.tracking_run`: the laboratory experiment of Section 7.2: a whole
  tracking run over a recording (what ``heart-tracker track`` and ``benchmarks/tracking.py``
  run), evaluated against the ground truth, with the one-step prediction compared with
  ARX(9) and holding the last measurement. It drives the tracking session.

The room to the right of tracking: it may use every room, and no room uses it. Writing
figures is the app's (:mod:`app.paper_sim_figure`).
"""

from core.experiments.paper_sim import (
    METHOD_LABELS,
    PAPER_TABLE_1,
    MethodError,
    PaperModel,
    PaperSimConfig,
    PaperSimResult,
    build_paper_model,
    run_paper_simulation,
)
from core.experiments.tracking_run import (
    RunResult,
    arx_one_step,
    compare_predictors,
    run_recording,
)

__all__ = [
    "METHOD_LABELS",
    "PAPER_TABLE_1",
    "MethodError",
    "PaperModel",
    "PaperSimConfig",
    "PaperSimResult",
    "RunResult",
    "arx_one_step",
    "build_paper_model",
    "compare_predictors",
    "run_paper_simulation",
    "run_recording",
]
