"""``fleetscan bench paper``: the paper's experiments (Tables III, IV, V, VII), with statistics and plots.

The experiment table (:func:`paper_rows`) is declarative: one :class:`PaperRow`
per column of the paper's Tables III, IV and VII, with the mission it stands
for (scene, fleet, architecture, planner, depth noise, odometry drift,
penalty terms, time cap) and the paper's value for every cell, copied from
the paper's text.  Table V has no missions of its own: its cells
(:func:`table_v_cells`) are derived from the Table III NNB and centralized
TSGA rows.  One more table is ours (:func:`_table_sensitivity`, ``--only S``):
Table III's Powerplant single-UAV and 3-UAV TSGA columns at lower W_th and with
depth frames at 2 Hz, and all its noisy Powerplant columns at 5 Hz, to measure
how much of our time gap to the paper the known / unknown threshold and the
integration rate account for.

Every (row, trial) is one in-process mission (:func:`fleetscan.deploy.run.run_inproc`,
deterministic for its seed; the seed is the trial index) run in its own
worker process, with outputs in ``DIR/runs/<row_id>/trial_<k>/``
(``metrics.json``, ``mesh.ply``, ``paths.png``, ``trajectories.npz`` from
the runner, plus ``timeline.json`` and ``bench_trial.json`` from here).
``bench_trial.json`` is written last and holds the trial's config hash (the
effective :class:`~fleetscan.sims.mission_config.MissionConfig` and a
fingerprint of the scene geometry): a rerun skips a trial whose
``metrics.json`` exists and whose hash matches, and reruns it otherwise.
Rows with the same effective mission (Table IV's default penalty pair with
perfect depth is Table III's ``[6]`` column) share one set of runs.

Engines: ``local`` (default) is a :class:`concurrent.futures.ProcessPoolExecutor`
of spawned workers, as many as the cores and the memory estimate
(:func:`estimate_trial_memory_mb`) allow; ``dask`` submits the same worker
function to a ``dask.distributed`` cluster (optional dependency
``fleetscan[paper-cluster]``; the output directory must be on a file system
every worker sees).

Aggregation (:func:`aggregate_row`): per row the mean and sample standard
deviation (ddof = 1) over trials of every metric of :data:`METRICS`; the
time gain of a trial is ``100 (1 - T / mean(T_ref))`` with ``T_ref`` the
completion times of the row's reference (the noisy single-UAV row ``[6]*``
of the same scene in Table III, the single robot in Table VII), so the mean
gain is the paper's gain of the means.  Table V's gains are
``100 (1 - X_TSGA / mean(X_NNB))`` per TSGA trial, the same way.  Trials that
hit the time cap are reported as capped and count the cap as their completion
time in the "Completion time" cells (a lower bound); in the gains a capped
trial's time and path are those at which it first reached the paper's coverage
(:func:`effective_time_path`; Table V: the lower of the two rows' coverages),
since gains of caps (multiples of the paper's times) would restate the paper's
ratios.  A row's cap is :data:`CAP_FACTOR` times the paper's completion time
(at least 10 min).

Outputs: ``DIR/results.csv`` (one line per table row and metric),
``DIR/results.md`` (the paper's layout, every cell ``ours ± std (paper) Δ``),
``DIR/plots/*.png`` and ``DIR/figures/paths_<row_id>.png`` (each row's first
trial paths figure, the Fig. 5 / Fig. 7 equivalents).

Every trial samples its coverage about 30 times over the mission
(``run_inproc(coverage_every_s=...)``, :mod:`fleetscan.deploy.timeline`):
``timeline.json`` and the coverage-over-time plot.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import fnmatch
import hashlib
import json
import logging
import math
import os
import shutil
import sys
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from fleetscan.common.errors import ConfigError

log = logging.getLogger("fleetscan.bench.paper")

# ---------------------------------------------------------------------------
# metrics and paper data

#: (key, label as the paper prints it, unit) in the paper's row order; wall time is ours only
METRICS: tuple[tuple[str, str, str], ...] = (
    ("path_length_m", "Path length [m]", "m"),
    ("completion_time_s", "Completion time [min.]", "s"),
    ("time_gain_pct", "Time gain [%]", "%"),
    # ours only, against the paper's completion time and path: where a trial is capped, these say
    # how long and how far it took to reach the coverage the paper reports (from the coverage timeline)
    ("time_to_paper_coverage_s", "Time to the paper's coverage [min.] (paper: completion time)", "s"),
    ("path_to_paper_coverage_m", "Path to the paper's coverage [m] (paper: path length)", "m"),
    ("coverage_pct", "Surface coverage [%]", "%"),
    ("err_mean_cm", "M3C2 avg. error [cm]", "cm"),
    ("err_std_cm", "M3C2 std. error [cm]", "cm"),
    ("rmse_cm", "RMSE [cm]", "cm"),
    ("data_gb", "Data exchanged [GB]", "GB"),
    ("bandwidth_mbps", "Bandwidth [Mb/s]", "Mb/s"),
    ("wall_time_s", "Wall time [s]", "s"),
    # ours only, the simulator's audits: how close the bodies came to the true mesh and to each other
    ("mesh_clearance_m", "Closest approach to the true mesh [m]", "m"),
    ("robot_separation_m", "Closest robot pair, centre to centre [m]", "m"),
    ("robot_contact_s", "Robot-robot contact (centres closer than both radii) [s]", "s"),
)
METRIC_KEYS = tuple(k for k, _, _ in METRICS)

#: derived metrics compared with another of the paper's cells
_PAPER_PEER = {"time_to_paper_coverage_s": "completion_time_s", "path_to_paper_coverage_m": "path_length_m"}


def paper_value(paper: dict, key: str) -> float | None:
    """The paper's value a cell of metric ``key`` is compared with (see :data:`_PAPER_PEER`)."""
    return paper.get(_PAPER_PEER.get(key, key))


def to_paper_coverage(timeline: list | None, paper_coverage_pct: float | None) -> tuple[float, float]:
    """``(t_s, path_m)`` of the first coverage sample at or above the paper's coverage, NaN if never.

    The resolution is the trial's sampling period (:func:`coverage_period_s`, about 1/30 of its cap)."""
    if not timeline or paper_coverage_pct is None:
        return float("nan"), float("nan")
    for row in timeline:
        cov = row.get("coverage_pct")
        if isinstance(cov, (int, float)) and cov >= paper_coverage_pct:
            path = row.get("path_m")
            return float(row["t_s"]), float(path) if isinstance(path, (int, float)) else float("nan")
    return float("nan"), float("nan")


#: Table V's two gains, and (ours) the coverage of both planners at one time
GAIN_METRICS: tuple[tuple[str, str], ...] = (
    ("path_length_gain_pct", "Path length gain [%]"),
    ("completion_time_gain_pct", "Completion time gain [%]"),
    ("coverage_diff_pts", "Coverage at the shorter cap, TSGA − NNB [points] (ours)"),
)


def coverage_at_s(m: dict, t_s: float) -> float:
    """A trial's surface coverage (%) at simulated time ``t_s``.

    From its end on (completion or cap) its final coverage: a finished mission scans no more.
    Before, interpolated in its coverage timeline (0 % at t = 0; NaN without a timeline)."""
    end = m.get("completion_time_s")
    if isinstance(end, (int, float)) and math.isfinite(end) and t_s >= end:
        cov = m.get("coverage_pct")
        return float(cov) if isinstance(cov, (int, float)) else float("nan")
    pts = sorted((float(r["t_s"]), float(r["coverage_pct"])) for r in (m.get("timeline") or m.get("coverage_timeline") or [])
                 if isinstance(r.get("t_s"), (int, float)) and isinstance(r.get("coverage_pct"), (int, float)))
    if not pts:
        return float("nan")
    ts, cs = zip(*([(0.0, 0.0)] + pts))
    return float(np.interp(t_s, ts, cs))

#: bytes per gigabyte of the data-exchanged figures (decimal, as network volumes are counted)
BYTES_PER_GB = 1e9


def paper_time_s(text: str) -> float:
    """A completion time as the paper prints it, in seconds.

    ``"33'10\\""`` -> 1990.0, ``"36'"`` -> 2160.0, ``"32"`` (bare minutes) -> 1920.0.
    """
    t = text.strip()
    if "'" in t:
        minutes, _, rest = t.partition("'")
        seconds = rest.rstrip('"').strip()
        return 60.0 * float(minutes) + (float(seconds) if seconds else 0.0)
    return 60.0 * float(t)


def format_min_s(seconds: float, signed: bool = False) -> str:
    """``1990.0`` -> ``33'10"`` (the paper's notation); ``signed`` prefixes + or -."""
    if seconds is None or not math.isfinite(seconds):
        return "—"
    sign = ("-" if seconds < 0 else "+") if signed else ("-" if seconds < 0 else "")
    total = int(round(abs(seconds)))
    return f"{sign}{total // 60}'{total % 60:02d}\""


def _paper(path_m=None, time=None, gain=None, coverage=None, err_mean=None, err_std=None, rmse=None,
           data_gb=None, bandwidth=None) -> dict:
    """The paper's cells of one column as metric key -> value (times given as the paper prints them)."""
    cells = {"path_length_m": path_m, "completion_time_s": None if time is None else paper_time_s(time),
             "time_gain_pct": gain, "coverage_pct": coverage, "err_mean_cm": err_mean, "err_std_cm": err_std,
             "rmse_cm": rmse, "data_gb": data_gb, "bandwidth_mbps": bandwidth}
    return {k: float(v) for k, v in cells.items() if v is not None}


@dataclass(frozen=True)
class PaperRow:
    """One column of a paper table and the mission that reproduces it.

    Attributes
    ----------
    row_id : str
        Unique id, also the run directory name (``III-powerplant-3uav-central``).
    table : str
        "III", "IV" or "VII" (Table V is derived, see :class:`TableVCell`), or :data:`SENSITIVITY_TABLE`
        (ours, beyond the paper: run only when ``--only`` asks for it).
    scene : str
        Scene key: a built-in scene name, replaceable by a mesh with ``--scene KEY=PATH``.
    column : str
        The paper's column label ("[6]*", "NNB", "Central.", "λtc 0.3 / λic 0.03", ...).
    n_robots : int
        Team size; the robots are the scene's default kind (UAVs or UGVs).
    arch : {"single", "centralized", "distributed"}
    planner : {"tsga", "nnb"}
    noise, drift : bool
        Stereo depth noise and odometry drift.
    lambda_tc, lambda_ic : float or None
        Penalty terms; None keeps the scene profile's (Table II / VI).
    max_sim_time_s : float
        Time cap of the mission in simulated seconds.
    voxel_m : float or None
        TSDF voxel override (the quick set's coarse Powerplant); None keeps the profile's.
    w_th : float or None
        Known / unknown threshold W_th override (the sensitivity table); None keeps the scene profile's
        (Table II: 0.3) or the ``--config`` file's.
    frame_period_s : float or None
        Seconds between two depth frames of every robot (the sensitivity table: frames at 2 and 5 Hz; the
        simulator step becomes the largest that divides it, at most 0.5 s); None keeps the robot config's
        (1 s: one frame per second, issue 3) or the ``--config`` file's.
    reference : str or None
        Row id whose completion times the time gain is measured against (None: no gain).
    paper : dict
        Metric key (:data:`METRIC_KEYS`) -> the paper's value; missing keys are cells the paper does not print.
    runnable : bool
        False for a column that is another method ([8] in Table III): paper values only.
    note : str
        Shown under the table (deviations, inferred values).
    """

    row_id: str
    table: str
    scene: str
    column: str
    n_robots: int
    arch: str
    planner: str = "tsga"
    noise: bool = True
    drift: bool = False
    lambda_tc: float | None = None
    lambda_ic: float | None = None
    max_sim_time_s: float = 3600.0
    voxel_m: float | None = None
    w_th: float | None = None
    frame_period_s: float | None = None
    reference: str | None = None
    paper: dict = field(default_factory=dict, compare=False, hash=False)
    runnable: bool = True
    note: str = ""

    def __post_init__(self) -> None:
        if self.table not in ("III", "IV", "VII", SENSITIVITY_TABLE):
            raise ConfigError(f"row {self.row_id}: table must be III, IV, VII or {SENSITIVITY_TABLE}, "
                              f"got {self.table!r}")
        if self.w_th is not None and not self.w_th > 0:
            raise ConfigError(f"row {self.row_id}: w_th must be > 0, got {self.w_th}")
        if self.frame_period_s is not None and not (0 < self.frame_period_s < math.inf):
            raise ConfigError(f"row {self.row_id}: frame_period_s must be > 0 and finite, got {self.frame_period_s}")
        if self.arch not in ("single", "centralized", "distributed"):
            raise ConfigError(f"row {self.row_id}: bad arch {self.arch!r}")
        if (self.arch == "single") != (self.n_robots == 1):
            raise ConfigError(f"row {self.row_id}: arch 'single' iff one robot (got {self.n_robots} robots)")
        if self.planner not in ("tsga", "nnb"):
            raise ConfigError(f"row {self.row_id}: bad planner {self.planner!r}")
        if not self.max_sim_time_s > 0:
            raise ConfigError(f"row {self.row_id}: max_sim_time_s must be > 0")
        bad = set(self.paper) - set(METRIC_KEYS)
        if bad:
            raise ConfigError(f"row {self.row_id}: unknown paper metrics {sorted(bad)}")

    @property
    def team_label(self) -> str:
        """Short label of the architecture / planner for plot legends."""
        if self.arch == "single":
            return "single"
        if self.arch == "distributed":
            return "distributed (dist-TSGA)"
        return f"centralized ({self.planner.upper()})"


@dataclass(frozen=True)
class TableVCell:
    """One column of Table V: centralized TSGA against NNB for a scene and team size."""

    scene: str
    n_robots: int
    nnb_row: str
    tsga_row: str
    paper: dict  # GAIN_METRICS key -> the paper's value

    @property
    def cell_id(self) -> str:
        return f"V-{self.scene}-{self.n_robots}uav"


#: a row's time cap is this many times the paper's completion time: room to finish when we are slower
#: (a capped trial's coverage says little), yet bounded (the full suite already takes hours)
CAP_FACTOR = 3.0


def _cap_s(paper_time: str, factor: float = CAP_FACTOR, floor_s: float = 600.0) -> float:
    """Time cap of a row: ``factor`` times the paper's completion time, whole minutes, at least ``floor_s``."""
    return max(floor_s, 60.0 * math.ceil(factor * paper_time_s(paper_time) / 60.0))


def _table_iii() -> list[PaperRow]:
    rows: list[PaperRow] = []
    # Powerplant; [6] = single UAV with perfect depth, [6]* = with noise (the time-gain reference)
    pp = "III-powerplant-1uav-noisy"
    rows += [
        PaperRow("III-powerplant-1uav-perfect", "III", "powerplant", "[6]", 1, "single", noise=False,
                 max_sim_time_s=_cap_s("32"),
                 paper=_paper(780, "32", None, 91.5, 0.14, 5.85, 5.86)),
        PaperRow(pp, "III", "powerplant", "[6]*", 1, "single", max_sim_time_s=_cap_s("33'10\""),
                 paper=_paper(785, "33'10\"", None, 90.4, -0.13, 7.51, 7.51)),
        PaperRow("III-powerplant-3uav-nnb", "III", "powerplant", "NNB", 3, "centralized", "nnb",
                 max_sim_time_s=_cap_s("11'09\""), reference=pp,
                 paper=_paper(1038, "11'09\"", 66.4, 90.0, -0.15, 7.52, 7.52)),
        PaperRow("III-powerplant-3uav-central", "III", "powerplant", "Central.", 3, "centralized",
                 max_sim_time_s=_cap_s("10'20\""), reference=pp,
                 paper=_paper(790, "10'20\"", 68.8, 91.0, -0.26, 7.54, 7.55)),
        PaperRow("III-powerplant-3uav-distrib", "III", "powerplant", "Distrib.", 3, "distributed",
                 max_sim_time_s=_cap_s("9'56\""), reference=pp,
                 paper=_paper(781, "9'56\"", 70.0, 95.9, 0.62, 3.33, 3.39)),
        PaperRow("III-powerplant-5uav-nnb", "III", "powerplant", "NNB", 5, "centralized", "nnb",
                 max_sim_time_s=_cap_s("6'51\""), reference=pp,
                 paper=_paper(1113, "6'51\"", 79.4, 90.5, -0.11, 7.50, 7.50)),
        PaperRow("III-powerplant-5uav-central", "III", "powerplant", "Central.", 5, "centralized",
                 max_sim_time_s=_cap_s("6'22\""), reference=pp,
                 paper=_paper(879, "6'22\"", 80.8, 90.6, -0.3, 7.52, 7.52)),
        PaperRow("III-powerplant-5uav-distrib", "III", "powerplant", "Distrib.", 5, "distributed",
                 max_sim_time_s=_cap_s("6'09\""), reference=pp,
                 paper=_paper(872, "6'09\"", 81.5, 95.6, -0.73, 3.43, 3.51)),
    ]
    sol = "III-sol-1uav-noisy"
    rows += [
        PaperRow("III-sol-1uav-perfect", "III", "sol", "[6]", 1, "single", noise=False,
                 max_sim_time_s=_cap_s("36'"), paper=_paper(547.0, "36'", None, 92.3, 0.29, 3.41, 3.43)),
        PaperRow(sol, "III", "sol", "[6]*", 1, "single", max_sim_time_s=_cap_s("37'"),
                 paper=_paper(550.0, "37'", None, 91.2, -0.02, 3.67, 3.67)),
        PaperRow("III-sol-3uav-nnb", "III", "sol", "NNB", 3, "centralized", "nnb",
                 max_sim_time_s=_cap_s("13'10\""), reference=sol,
                 paper=_paper(733.0, "13'10\"", 64.4, 91.1, -0.80, 3.61, 3.69)),
        PaperRow("III-sol-3uav-central", "III", "sol", "Central.", 3, "centralized",
                 max_sim_time_s=_cap_s("10'18\""), reference=sol,
                 paper=_paper(721.0, "10'18\"", 72.2, 91.0, -0.03, 3.69, 3.69)),
        PaperRow("III-sol-5uav-nnb", "III", "sol", "NNB", 5, "centralized", "nnb",
                 max_sim_time_s=_cap_s("7'30\""), reference=sol,
                 paper=_paper(580.0, "7'30\"", 79.7, 90.9, 0.06, 3.65, 3.65)),
        PaperRow("III-sol-5uav-central", "III", "sol", "Central.", 5, "centralized",
                 max_sim_time_s=_cap_s("6'45\""), reference=sol,
                 paper=_paper(574.2, "6'45\"", 81.8, 91.1, -0.01, 3.66, 3.66)),
    ]
    rows += [
        PaperRow("III-cb-1uav-other", "III", "cb", "[8]", 1, "single", runnable=False,
                 paper=_paper(641, "27'38\"", None, 94.6, -1.06, 7.22, 7.29),
                 note="[8] is another method (the simulator authors'); paper values only"),
        PaperRow("III-cb-1uav-perfect", "III", "cb", "[6]", 1, "single", noise=False,
                 max_sim_time_s=_cap_s("25'20\""), paper=_paper(632, "25'20\"", None, 95.7, 0.28, 6.34, 6.34)),
    ]
    return rows


#: Table IV: (lambda_tc, lambda_ic, path length m) per column, as printed.  The text prints
#: five lambda_ic but only four lambda_tc per scene; the fifth lambda_tc is taken as 0.01, the
#: mirror of the first pair (the columns swap the two terms from (0.35, 0.01) to (·, 0.35)).
TABLE_IV: dict[str, tuple[tuple[float, float, float], ...]] = {
    "powerplant": ((0.35, 0.01, 787), (0.3, 0.03, 780), (0.15, 0.15, 795), (0.03, 0.3, 814), (0.01, 0.35, 822)),
    "sol": ((0.35, 0.01, 578), (0.3, 0.03, 559), (0.17, 0.15, 550), (0.03, 0.3, 587), (0.01, 0.35, 601)),
}
#: which Table IV lambda_tc values are inferred rather than printed: (scene, column index)
TABLE_IV_INFERRED = {("powerplant", 4), ("sol", 4)}


def _table_iv() -> list[PaperRow]:
    # Perfect depth, as Table III's [6]: Powerplant's (0.3, 0.03) column is [6]'s 780 m.
    caps = {"powerplant": _cap_s("32"), "sol": _cap_s("36'")}
    rows = []
    for scene, cols in TABLE_IV.items():
        for k, (tc, ic, path_m) in enumerate(cols):
            inferred = (scene, k) in TABLE_IV_INFERRED
            rows.append(PaperRow(f"IV-{scene}-tc{tc:g}-ic{ic:g}", "IV", scene, f"λtc {tc:g} / λic {ic:g}", 1,
                                 "single", noise=False, lambda_tc=tc, lambda_ic=ic, max_sim_time_s=caps[scene],
                                 paper=_paper(path_m),
                                 note="λtc = 0.01 inferred (not printed in the paper's text)" if inferred else ""))
    return rows


def _table_vii() -> list[PaperRow]:
    arena, parking = "VII-arena-1ugv", "VII-parking-1ugv"
    # Table VII: odometry drift on for every row (the paper's visual odometry drifts)
    common = {"drift": True}
    return [
        PaperRow(arena, "VII", "arena", "—", 1, "single", max_sim_time_s=_cap_s("2'53\""), **common,
                 paper=_paper(20.6, "2'53\"", None, 85.6, 0.27, 3.99, 4.00, 0.750, 35.51)),
        PaperRow("VII-arena-2ugv-central", "VII", "arena", "Central.", 2, "centralized", reference=arena,
                 max_sim_time_s=_cap_s("2'45\""), **common,
                 paper=_paper(27.0, "2'45\"", 6.25, 80.3, 0.40, 4.16, 4.18, 0.888, 44.09),
                 note="the paper's 6.25 % gain does not follow from its 2'45\" vs 2'53\" (4.6 %); copied as printed"),
        PaperRow("VII-arena-2ugv-distrib", "VII", "arena", "Distrib.", 2, "distributed", reference=arena,
                 max_sim_time_s=_cap_s("2'37\""), **common,
                 paper=_paper(24.2, "2'37\"", 9.25, 91.0, 0.12, 3.33, 3.33, 0.501, 26.14)),
        PaperRow(parking, "VII", "parking", "—", 1, "single", max_sim_time_s=_cap_s("13'56\""), **common,
                 paper=_paper(106.0, "13'56\"", None, 89.1, 0.01, 8.37, 8.37, 4.849, 47.52)),
        PaperRow("VII-parking-2ugv-central", "VII", "parking", "Central.", 2, "centralized", reference=parking,
                 max_sim_time_s=_cap_s("11'06\""), **common,
                 paper=_paper(113.6, "11'06\"", 20.30, 81.1, -0.48, 8.29, 8.30, 6.029, 74.16)),
        PaperRow("VII-parking-2ugv-distrib", "VII", "parking", "Distrib.", 2, "distributed", reference=parking,
                 max_sim_time_s=_cap_s("10'41\""), **common,
                 paper=_paper(107.1, "10'41\"", 23.30, 88.4, 0.07, 5.85, 5.85, 3.031, 38.74)),
        PaperRow("VII-parking-3ugv-central", "VII", "parking", "Central.", 3, "centralized", reference=parking,
                 max_sim_time_s=_cap_s("10'14\""), **common,
                 paper=_paper(134.2, "10'14\"", 26.60, 76.4, -0.18, 8.93, 8.94, 10.715, 142.96)),
        PaperRow("VII-parking-4ugv-central", "VII", "parking", "Central.", 4, "centralized", reference=parking,
                 max_sim_time_s=_cap_s("9'36\""), **common,
                 paper=_paper(161.0, "9'36\"", 31.10, 73.0, 0.61, 8.97, 8.99, 13.271, 188.74)),
    ]


#: the sensitivity table's id: how our results on the paper's Powerplant move with W_th (not a paper table)
SENSITIVITY_TABLE = "S"
#: W_th values of the sensitivity table (Table II: 0.3, the Table III rows)
SENSITIVITY_W_TH = (0.1, 0.05)
#: depth-frame periods of the sensitivity table (seconds; Table II's W_th): the paper's map is updated "at about
#: 1 Hz" without saying whether an update fuses one depth map or every map received since the last
SENSITIVITY_FRAME_PERIODS_S = (0.5, 0.2)
#: frame periods whose rows cover every noisy Powerplant column of Table III (the others: the single UAV and
#: 3-UAV TSGA only): at 5 Hz one UAV reaches the paper's figures at 2000 s, so the whole table is worth having
SENSITIVITY_FULL_TABLE_PERIODS_S = (0.2,)


def _table_sensitivity() -> list[PaperRow]:
    """Table III's Powerplant [6]* and 3-UAV TSGA columns again at lower W_th and with depth frames at 2 Hz,
    and every noisy Powerplant column of Table III with depth frames at 5 Hz.

    Why: our time and path to the paper's coverage are ~2.5x the paper's at Table II's W_th = 0.3 of
    1/z^2 weights (a surface at delta_pose = 4.7 m is known only after ~7 frames; nearly every ISE waits
    for observed space below W_th, ``benchmarks/bench_ise_frontier.py``); these rows measure how much of
    that gap the threshold, or a faster integration at the same threshold, accounts for.  Each row keeps
    the paper's Table III values as its reference cells; the 3-UAV rows' time gain is against the single
    UAV with the same change.
    """
    base = {r.row_id: r for r in _table_iii()}

    single = "III-powerplant-1uav-noisy"
    pair = (single, "III-powerplant-3uav-central")
    every = tuple(r.row_id for r in base.values() if r.scene == "powerplant" and r.noise and r.runnable)

    def variants(columns: tuple[str, ...], tag: str, label: str, what: str, **knob) -> list[PaperRow]:
        # Table III's ``columns`` with one knob changed; the teams' gains against the single UAV so changed
        single_id = "S-" + single.removeprefix("III-") + tag
        return [dataclasses.replace(
            base[c], row_id="S-" + c.removeprefix("III-") + tag, table=SENSITIVITY_TABLE,
            column=f"{base[c].column} {label}", reference=None if c == single else single_id,
            note=f"{what}; paper values: Table III"
                 + ("" if c == single else "; time gain vs the single UAV with the same change"), **knob)
            for c in columns]

    rows = []
    for w in SENSITIVITY_W_TH:
        rows += variants(pair, f"-wth{w:g}", f"W_th {w:g}", f"W_th = {w:g} instead of Table II's 0.3", w_th=w)
    for period in SENSITIVITY_FRAME_PERIODS_S:
        rows += variants(every if period in SENSITIVITY_FULL_TABLE_PERIODS_S else pair, f"-{1.0 / period:g}hz",
                         f"frames {1.0 / period:g} Hz", f"depth frames every {period:g} s instead of 1 s (W_th 0.3)",
                         frame_period_s=period)
    return rows


def _sensitivity_knob(row: PaperRow) -> str:
    """What a sensitivity row changes, for listings."""
    parts = ([f"W_th {row.w_th:g}"] if row.w_th is not None else []) + (
        [f"frames every {row.frame_period_s:g} s"] if row.frame_period_s is not None else [])
    return ", ".join(parts)


def paper_rows() -> list[PaperRow]:
    """Every column of Tables III, IV and VII, in the paper's order, then the sensitivity table."""
    return _table_iii() + _table_iv() + _table_vii() + _table_sensitivity()


def table_v_cells() -> list[TableVCell]:
    """Table V, derived from the Table III NNB and centralized TSGA rows."""
    def cell(scene, n, path_gain, time_gain):
        return TableVCell(scene, n, f"III-{scene}-{n}uav-nnb", f"III-{scene}-{n}uav-central",
                          {"path_length_gain_pct": path_gain, "completion_time_gain_pct": time_gain})
    return [cell("powerplant", 3, 23.90, 7.32), cell("powerplant", 5, 21.00, 7.06),
            cell("sol", 3, 1.64, 21.80), cell("sol", 5, 1.00, 10.00)]


#: quick set: base row id -> overrides (same code path, one trial, short caps, a coarse Powerplant).
#: Powerplant cap: the UAV starts on the line y = -24 m, more than the 8 m camera range from every wall
#: near x = 0, and spends its first ~300 s mapping the open apron; a 240 s cap ended there (seed 0,
#: 0.6 m: coverage 0.64 %, 96 % of the reconstruction was floor; 0.3 m: 1.2 %).  Coverage over time,
#: seed 0: 0.6 m 3.3 % at 360 s, 22.6 % at 1200 s, 41.8 % at 1800 s, 44.1 % at 2400 s; 0.3 m 8.6 % at
#: 480 s, 26.7 % at 1200 s, 40.4 % at 1680 s, 47.6 % at 2400 s, at 4.3x the wall time.  At 1800 s the
#: coarse map tracks the profile's one and the mesh is mostly structure.
QUICK_OVERRIDES: dict[str, dict] = {
    "VII-arena-1ugv": {"max_sim_time_s": 360.0},
    "VII-arena-2ugv-central": {"max_sim_time_s": 360.0},
    "VII-arena-2ugv-distrib": {"max_sim_time_s": 360.0},
    "III-powerplant-1uav-noisy": {"max_sim_time_s": 1800.0, "voxel_m": 0.6},
}
QUICK_SUFFIX = "-quick"


def quick_rows() -> list[PaperRow]:
    """The CI set: :data:`QUICK_OVERRIDES` applied to their paper rows (ids get :data:`QUICK_SUFFIX`)."""
    base = {r.row_id: r for r in paper_rows()}
    out = []
    for rid, over in QUICK_OVERRIDES.items():
        r = base[rid]
        ref = r.reference + QUICK_SUFFIX if r.reference in QUICK_OVERRIDES else None
        note = "quick: reduced configuration (" + ", ".join(f"{k}={v:g}" for k, v in over.items()) + \
               "), not comparable to the paper"
        out.append(dataclasses.replace(r, row_id=rid + QUICK_SUFFIX, reference=ref, note=note, **over))
    return out


def select_rows(rows: list[PaperRow], only: list[str] | None) -> list[PaperRow]:
    """Rows matching any ``--only`` pattern (a table id or an fnmatch glob over row ids), plus their references.

    ``"V"`` selects the Table III rows Table V is derived from.  Without ``--only`` every paper
    table runs; the sensitivity table (:data:`SENSITIVITY_TABLE`) only when asked for: by its id or
    by a glob that starts with it (``'S-*wth0.1'``).

    Raises
    ------
    ConfigError
        A pattern that matches no table and no row.
    """
    if not only:
        return [r for r in rows if r.table != SENSITIVITY_TABLE]
    by_id = {r.row_id: r for r in rows}
    chosen: set[str] = set()
    tables = {r.table for r in rows}
    for pattern in only:
        hit = set()
        if pattern == "V":
            for c in table_v_cells():
                hit |= {rid for rid in (c.nnb_row, c.tsga_row) if rid in by_id}
        elif pattern in tables:
            hit = {r.row_id for r in rows if r.table == pattern}
        else:
            # a glob reaches the sensitivity rows only when it names them ('S-...'): '*powerplant*' means
            # the paper's columns
            hit = {r.row_id for r in rows if fnmatch.fnmatchcase(r.row_id, pattern)
                   and (r.table != SENSITIVITY_TABLE or pattern.startswith(SENSITIVITY_TABLE))}
        if not hit:
            raise ConfigError(f"--only {pattern!r} matches no table (III, IV, V, VII, {SENSITIVITY_TABLE}) and no "
                              f"row id; "
                              f"rows are e.g. {', '.join(list(by_id)[:3])} (see --list)")
        chosen |= hit
    # a time gain needs its reference row
    for rid in list(chosen):
        ref = by_id[rid].reference
        if ref is not None and ref in by_id:
            chosen.add(ref)
    return [r for r in rows if r.row_id in chosen]


# ---------------------------------------------------------------------------
# scenes and mission configs


def parse_scene_overrides(specs: list[str] | None, known: set[str]) -> dict[str, str]:
    """``["powerplant=/data/pp.ply"]`` -> ``{"powerplant": "/data/pp.ply"}``.

    Raises
    ------
    ConfigError
        Not ``KEY=PATH``, a key that names no scene of the tables, a path that does not exist, or a key twice.
    """
    out: dict[str, str] = {}
    for spec in specs or []:
        key, sep, path = spec.partition("=")
        key, path = key.strip(), path.strip()
        if not sep or not key or not path:
            raise ConfigError(f"--scene {spec!r}: expected SCENE=PATH, e.g. powerplant=../shared/scenes/powerplant.ply")
        if key not in known:
            raise ConfigError(f"--scene {spec!r}: unknown scene {key!r}; the tables use {sorted(known)}")
        if key in out:
            raise ConfigError(f"--scene {key} given twice")
        if not os.path.isfile(path):
            raise ConfigError(f"--scene {spec!r}: no such file {path!r}")
        out[key] = os.path.abspath(path)
    return out


_SCENE_CACHE: dict[tuple, object] = {}


def load_scene(key: str, path: str | None):
    """The scene of a table key: the built-in scene, or the mesh at ``path`` with the key's profile (Table II / VI).

    Cached per process (a worker runs many trials of the same scene).
    """
    from fleetscan.sims.scenes import get_scene

    ck = (key, path)
    if ck not in _SCENE_CACHE:
        _SCENE_CACHE[ck] = get_scene(path, profile_from=key) if path else get_scene(key)
    return _SCENE_CACHE[ck]


def scene_fingerprint(scene) -> str:
    """Hash of what a mission sees of a scene: the render mesh, the volume and the profile."""
    from fleetscan.common.config import as_dict

    h = hashlib.sha256()
    for arr in (scene.render_mesh.vertices, scene.render_mesh.faces):
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(np.asarray([len(scene.structure.faces)], np.int64).tobytes())
    v = scene.volume
    h.update(json.dumps([list(map(float, v.lo_W)), list(map(float, v.hi_W)), float(v.ground_z),
                         [list(map(float, p)) for p in v.start_area], bool(v.indoor)]).encode())
    h.update(json.dumps(as_dict(scene.profile), sort_keys=True).encode())
    return h.hexdigest()[:16]


def row_overrides(row: PaperRow, kind: str, seed: int) -> dict:
    """The mission overrides (nested keys of :func:`build_mission_config`) of a row's trial."""
    planner: dict = {"kind": row.planner}
    if row.lambda_tc is not None:
        planner["lambda_tc"] = row.lambda_tc
    if row.lambda_ic is not None:
        planner["lambda_ic"] = row.lambda_ic
    o = {"fleet": (kind,) * row.n_robots, "arch": row.arch, "max_sim_time_s": float(row.max_sim_time_s),
         "seed": int(seed), "noise": {"enabled": bool(row.noise)}, "drift": {"enabled": bool(row.drift)},
         "planner": planner}
    tsdf = {}
    if row.voxel_m is not None:
        tsdf["voxel_m"] = float(row.voxel_m)
    if row.w_th is not None:
        tsdf["w_th"] = float(row.w_th)
    if tsdf:
        o["tsdf"] = tsdf
    if row.frame_period_s is not None:
        o[kind] = {"frame_period_s": float(row.frame_period_s)}
        # frames fall on simulator steps (MissionConfig checks it): a period that is not a multiple of the
        # default step gets the largest step that divides it (0.2 s frames, a 0.2 s step)
        from fleetscan.sims.mission_config import MissionConfig

        steps = math.ceil(row.frame_period_s / MissionConfig.dt_s - 1e-9)
        if steps * MissionConfig.dt_s != row.frame_period_s:
            o["dt_s"] = float(row.frame_period_s) / steps
    return o


def mission_config_for(row: PaperRow, scene, seed: int, config_file: str | None = None):
    """The effective MissionConfig of a row's trial: scene profile, then ``config_file``, then the row."""
    from fleetscan.sims.mission_config import build_mission_config

    return build_mission_config(scene, config_file, row_overrides(row, scene.profile.robot_kind, seed))


def config_hash(cfg, scene_fp: str) -> str:
    """Identity of a trial: the effective config (seed included) and the scene fingerprint."""
    from fleetscan.common.config import as_dict

    return _config_dict_hash(as_dict(cfg), scene_fp)


def _config_dict_hash(config: dict, scene_fp: str) -> str:
    """:func:`config_hash` of an effective config as a dict (``as_dict``, or as stored in metrics.json)."""
    blob = json.dumps({"config": config, "scene": scene_fp}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


#: resident memory of one worker before its map (interpreter, numba, embree, scene, evaluation), MB;
#: measured peak RSS of a 1-UGV arena run (0.23 M voxels): 279 MB
BASE_WORKER_MB = 300.0
#: bytes per map voxel including the planner's full-grid copies (a 0.1 m Powerplant map, 67 M voxels,
#: peaked at 1.7 GB: ~25 B per voxel)
BYTES_PER_VOXEL = 25.0
#: bytes per ground-truth point of the evaluation (points, normals, search tree); measured: the quick
#: Powerplant trial (5 770 m2 x 100 points/m2, a 0.6 m map) peaked 142 MB above the arena's
BYTES_PER_GT_POINT = 250.0


def estimate_trial_memory_mb(cfg, scene) -> float:
    """Conservative peak RSS of one in-process trial, MB.

    One map per robot (distributed) or per robot plus the base station's (centralized) is assumed,
    each with the planner copies of :data:`BYTES_PER_VOXEL`, plus the evaluation's ground-truth
    cloud (:data:`BYTES_PER_GT_POINT` per point of ``cfg.eval.gt_density_per_m2`` over the structure).
    """
    from fleetscan.sims.mission import mapping_grid

    n_maps = len(cfg.fleet) + (1 if cfg.arch == "centralized" else 0)
    maps_b = BYTES_PER_VOXEL * mapping_grid(scene, cfg.tsdf).n_voxels * n_maps
    gt_b = BYTES_PER_GT_POINT * float(scene.structure.area) * cfg.eval.gt_density_per_m2
    return BASE_WORKER_MB + (maps_b + gt_b) / 1e6


def available_memory_mb() -> float | None:
    """MemAvailable of /proc/meminfo in MB (None where there is none)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def worker_count(jobs: int | None, n_tasks: int, peak_mb: float, avail_mb: float | None) -> int:
    """Workers: at most ``jobs`` (default: the cores), the tasks, and 80 % of the free memory over ``peak_mb``."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    n = min(jobs if jobs else cores, max(1, n_tasks))
    if avail_mb is not None and peak_mb > 0:
        n = min(n, max(1, int(0.8 * avail_mb // peak_mb)))
    return max(1, n)


# ---------------------------------------------------------------------------
# trials


@dataclass(frozen=True)
class TrialTask:
    """Everything a worker needs for one (row, trial); picklable."""

    row_id: str
    trial: int
    scene_key: str
    scene_path: str | None
    config_file: str | None
    overrides: dict
    config_hash: str
    run_dir: str
    est_memory_mb: float = 0.0


_CODE_FINGERPRINT: list[str] = []


def code_fingerprint() -> str:
    """Hash of the mission code: every .py of common/, agent/, sims/, basestation/ and deploy/ but the benches.

    Recorded with each trial (not part of its config hash: a resumed suite keeps results of older code,
    and results.md says how many trials ran on code other than the current).
    """
    if not _CODE_FINGERPRINT:
        import fleetscan.common

        root = os.path.dirname(os.path.dirname(os.path.abspath(fleetscan.common.__file__)))
        h = hashlib.sha256()
        for sub in ("common", "agent", "sims", "basestation", "deploy"):
            for dirpath, dirnames, filenames in os.walk(os.path.join(root, sub)):
                dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
                for name in sorted(filenames):
                    if name.endswith(".py") and not (sub == "deploy" and name.startswith("bench")):
                        path = os.path.join(dirpath, name)
                        h.update(os.path.relpath(path, root).encode())
                        with open(path, "rb") as fh:
                            h.update(fh.read())
        _CODE_FINGERPRINT.append(h.hexdigest()[:12])
    return _CODE_FINGERPRINT[0]


def trial_dir(out_dir: str, run_row_id: str, trial: int) -> str:
    return os.path.join(out_dir, "runs", run_row_id, f"trial_{trial}")


#: config keys added after trials were run, each with the value that reproduces the behaviour from before
#: it existed (tested where the key was added).  A stored trial whose effective config lacks such a key is
#: the same mission as one with the key at that value: a resumed suite keeps it instead of re-running
#: hours of trials (session 15: ``planner.voxel_m`` had changed the hash of every earlier trial).  A key
#: whose default changes behaviour must never be listed here.
NEUTRAL_ADDED_KEYS: dict[tuple[str, str], object] = {
    ("planner", "voxel_m"): None,
    ("planner", "idle_wait_replan_s"): 5.0,
}


def _json_normal(d) -> object:
    return json.loads(json.dumps(d, sort_keys=True, default=str))


def same_mission_config(stored: dict, expected: dict) -> bool:
    """Is a stored trial's effective config (its metrics.json ``config``) the ``expected`` one (``as_dict``
    of the MissionConfig), up to :data:`NEUTRAL_ADDED_KEYS` absent from the stored one (at least one)?"""
    stored = _json_normal(stored)
    expected = _json_normal(expected)
    if not isinstance(stored, dict) or not isinstance(expected, dict):
        return False
    filled = 0
    for (section, key), neutral in NEUTRAL_ADDED_KEYS.items():
        sec = stored.get(section)
        if isinstance(sec, dict) and key not in sec:
            sec[key] = _json_normal(neutral)
            filled += 1
    return filled > 0 and stored == expected


def trial_done(run_dir: str, expected_hash: str, expected_config: dict | None = None,
               scene_fp: str | None = None) -> bool:
    """True if the trial's metrics.json exists and its bench_trial.json carries ``expected_hash``.

    With ``expected_config`` (``as_dict`` of the trial's MissionConfig) and ``scene_fp`` (today's scene
    fingerprint), a trial stored under another hash counts as done too if that hash is its stored config's
    on today's scene (so the scene is the same) and that config is ``expected_config`` up to
    :data:`NEUTRAL_ADDED_KEYS` (:func:`same_mission_config`).  Nothing is written: planning and reporting
    may run beside a suite, or on a read-only copy of its results.
    """
    meta_path = os.path.join(run_dir, "bench_trial.json")
    metrics_path = os.path.join(run_dir, "metrics.json")
    if not (os.path.isfile(metrics_path) and os.path.isfile(meta_path)):
        return False
    try:
        with open(meta_path) as fh:
            meta = json.load(fh)
        if meta.get("config_hash") == expected_hash:
            return True
        if expected_config is None or scene_fp is None:
            return False
        with open(metrics_path) as fh:
            stored = json.load(fh).get("config")
    except (OSError, ValueError, AttributeError):
        return False
    if not isinstance(stored, dict) or _config_dict_hash(stored, scene_fp) != meta.get("config_hash"):
        return False
    return same_mission_config(stored, expected_config)


def coverage_period_s(max_sim_time_s: float) -> float:
    """Simulated seconds between two coverage samples of a trial: about 30 per mission, at least 10 s."""
    return max(10.0, round(max_sim_time_s / 30.0))


def _write_json(path: str, obj) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.replace(tmp, path)


def run_trial(task: TrialTask) -> dict:
    """Run one trial in this process and write its outputs; the worker entry point of both engines.

    Returns
    -------
    outcome : dict
        ``row_id, trial, status ("ran" | "failed"), wall_s`` and, on success, the headline metrics,
        on failure ``error``.  Exceptions are caught (and written to ``error.txt``) so that one bad
        trial does not stop the suite.
    """
    from fleetscan.deploy.run import run_inproc
    from fleetscan.sims.mission_config import build_mission_config

    t0 = time.perf_counter()
    os.makedirs(task.run_dir, exist_ok=True)
    for stale in ("bench_trial.json", "error.txt"):
        with contextlib.suppress(FileNotFoundError):
            os.remove(os.path.join(task.run_dir, stale))
    try:
        code = code_fingerprint()  # before the mission imports its modules
        scene = load_scene(task.scene_key, task.scene_path)
        cfg = build_mission_config(scene, task.config_file, task.overrides)
        got = config_hash(cfg, scene_fingerprint(scene))
        if got != task.config_hash:
            raise ConfigError(f"{task.row_id} trial {task.trial}: the worker's config hash {got} differs from the "
                              f"submitter's {task.config_hash} (different code or scene on this worker?)")
        metrics = run_inproc(cfg, scene, task.run_dir, progress=False,
                             coverage_every_s=coverage_period_s(cfg.max_sim_time_s))
        _write_json(os.path.join(task.run_dir, "timeline.json"), metrics.get("coverage_timeline") or [])
        wall = time.perf_counter() - t0
        _write_json(os.path.join(task.run_dir, "bench_trial.json"),
                    {"row_id": task.row_id, "trial": task.trial, "seed": cfg.seed, "config_hash": task.config_hash,
                     "scene_key": task.scene_key, "scene_path": task.scene_path, "trial_wall_s": wall,
                     "code_fingerprint": code,
                     "est_memory_mb": task.est_memory_mb, "peak_rss_mb": metrics.get("peak_rss_mb")})
        return {"row_id": task.row_id, "trial": task.trial, "status": "ran", "wall_s": wall,
                "finished": metrics.get("finished"), "coverage_pct": metrics.get("coverage_pct"),
                "completion_time_s": metrics.get("completion_time_s")}
    except Exception as exc:  # one failed trial is reported, not fatal to the suite
        with open(os.path.join(task.run_dir, "error.txt"), "w") as fh:
            fh.write(traceback.format_exc())
        return {"row_id": task.row_id, "trial": task.trial, "status": "failed", "wall_s": time.perf_counter() - t0,
                "error": f"{type(exc).__name__}: {exc}"}


#: environment of every local worker: one BLAS thread (idle BLAS threads steal cores); numba threads
#: are set per run by :func:`worker_env`
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def worker_env(workers: int) -> dict[str, str]:
    """:data:`WORKER_ENV` with the cores shared out: each of ``workers`` workers gets ``cores // workers``
    numba threads (at least one), so that ``--jobs 1`` uses the whole machine and ``--jobs`` = cores
    one thread each (a mission's kernels give the same results for any thread count)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    threads = str(max(1, cores // max(1, int(workers))))
    return WORKER_ENV | {"NUMBA_NUM_THREADS": threads, "OMP_NUM_THREADS": threads}


@contextlib.contextmanager
def _environment(values: dict):
    """Set environment variables for spawned children, restoring the parent's afterwards."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _die_with_parent() -> None:
    """Pool initializer: the worker gets SIGTERM when the bench process dies, however it dies.

    Without it a killed or terminated ``fleetscan bench paper`` left its workers running their trials
    (measured: one ran on for 90 min); Linux only (prctl PR_SET_PDEATHSIG), a no-op elsewhere.
    """
    import ctypes
    import signal
    import sys

    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        return
    if os.getppid() == 1:  # the parent died before the call: nobody will signal us
        os._exit(1)


def run_tasks_local(tasks: list[TrialTask], workers: int, on_outcome) -> None:
    """Run ``tasks`` on a pool of ``workers`` spawned processes; ``on_outcome(outcome)`` as each ends.

    Spawned (not forked) so that the thread limits of :func:`worker_env` are in place before each
    worker imports numpy / numba.
    """
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with _environment(worker_env(workers)):
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=_die_with_parent) as pool:
            futures = {pool.submit(run_trial, t): t for t in tasks}
            try:
                for fut in as_completed(futures):
                    t = futures[fut]
                    try:
                        on_outcome(fut.result())
                    except Exception as exc:  # the worker process died (OOM kill, segfault)
                        on_outcome({"row_id": t.row_id, "trial": t.trial, "status": "failed", "wall_s": None,
                                    "error": f"worker died: {type(exc).__name__}: {exc}"})
            except KeyboardInterrupt:
                # finished trials are on disk (a rerun resumes); queued ones must not start
                pool.shutdown(wait=False, cancel_futures=True)
                raise


def run_tasks_dask(tasks: list[TrialTask], scheduler: str | None, workers: int, on_outcome) -> None:
    """Run ``tasks`` on a dask.distributed cluster (``scheduler`` address; None: a local cluster).

    The workers must have fleetscan installed and see the output directory; start them with one
    thread each (``OPENBLAS_NUM_THREADS=1 NUMBA_NUM_THREADS=1 dask worker ADDR --nthreads 1``).
    """
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise ConfigError("--engine dask needs dask.distributed: pip install 'fleetscan[paper-cluster]' "
                          f"({exc})") from None
    cluster = None
    if scheduler:
        client = Client(scheduler)
    else:
        env = worker_env(workers)
        with _environment(env):
            # env= as well: a worker the nanny restarts later starts from the nanny's own environment
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, env=env)
        client = Client(cluster)
    try:
        futures = client.map(run_trial, tasks, pure=False, key=[f"{t.row_id}-trial{t.trial}" for t in tasks])
        by_key = {f.key: t for f, t in zip(futures, tasks)}
        for fut in as_completed(futures):
            t = by_key[fut.key]
            try:
                on_outcome(fut.result())
            except Exception as exc:
                on_outcome({"row_id": t.row_id, "trial": t.trial, "status": "failed", "wall_s": None,
                            "error": f"dask task failed: {type(exc).__name__}: {exc}"})
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# ---------------------------------------------------------------------------
# planning a suite


@dataclass
class SuitePlan:
    """What a suite runs: rows, the run directory of each row (shared by identical missions), the tasks."""

    rows: list[PaperRow]
    n_trials: int
    #: row id -> the row id whose run directory holds its trials (itself unless an identical mission)
    run_of: dict[str, str]
    #: row id -> per-trial config hash (runnable rows only)
    hashes: dict[str, list[str]]
    #: tasks still to run (not done, or forced)
    tasks: list[TrialTask]
    #: trials skipped because their results exist
    skipped: int
    peak_memory_mb: float
    #: row id -> per-trial effective config (``as_dict``) and the row's scene fingerprint: a trial stored
    #: under an older hash is recognised by them (:func:`trial_done`)
    configs: dict[str, list[dict]] = field(default_factory=dict)
    scene_fps: dict[str, str] = field(default_factory=dict)


def _warn_if_off_scale(key: str, scene) -> None:
    """A substituted mesh keeps its table column's parameters: say so when its size is far from the built-in's."""
    ours = float(np.max(scene.structure.extents))
    builtin = float(np.max(load_scene(key, None).structure.extents))
    if not 0.5 <= ours / builtin <= 2.0:
        log.warning("--scene %s: the mesh is %.1f m across, the built-in %s %.1f m; the rows keep the %s "
                    "parameters of the paper (voxel %.2f m, range %.1f-%.1f m)", key, ours, key, builtin, key,
                    scene.profile.voxel_m, scene.profile.min_range_m, scene.profile.max_range_m)


def plan_suite(rows: list[PaperRow], n_trials: int, out_dir: str, scene_paths: dict[str, str] | None = None,
               config_file: str | None = None, force: bool = False) -> SuitePlan:
    """Configs, hashes and run directories of every (row, trial); the tasks that still need running."""
    from fleetscan.common.config import as_dict

    if n_trials < 1:
        raise ConfigError(f"--trials must be >= 1, got {n_trials}")
    scene_paths = scene_paths or {}
    for key, path in scene_paths.items():
        _warn_if_off_scale(key, load_scene(key, path))
    run_of: dict[str, str] = {}
    hashes: dict[str, list[str]] = {}
    configs: dict[str, list[dict]] = {}
    scene_fps: dict[str, str] = {}
    owner_of_hashes: dict[tuple, str] = {}
    tasks: list[TrialTask] = []
    skipped = 0
    peak = 0.0
    for row in rows:
        if not row.runnable:
            continue
        scene = load_scene(row.scene, scene_paths.get(row.scene))
        fp = scene_fingerprint(scene)
        cfgs = [mission_config_for(row, scene, k, config_file) for k in range(n_trials)]
        hs = [config_hash(c, fp) for c in cfgs]
        hashes[row.row_id] = hs
        configs[row.row_id] = [as_dict(c) for c in cfgs]
        scene_fps[row.row_id] = fp
        owner = owner_of_hashes.setdefault(tuple(hs), row.row_id)
        run_of[row.row_id] = owner
        if owner != row.row_id:
            continue  # the same missions are already planned under the owner's directory
        mem = estimate_trial_memory_mb(cfgs[0], scene)
        peak = max(peak, mem)
        for k, (cfg, h) in enumerate(zip(cfgs, hs)):
            d = trial_dir(out_dir, owner, k)
            if not force and trial_done(d, h, configs[row.row_id][k], fp):
                skipped += 1
                continue
            tasks.append(TrialTask(row.row_id, k, row.scene, scene_paths.get(row.scene), config_file,
                                   row_overrides(row, scene.profile.robot_kind, k), h, d, mem))
    # longest first (simulated time x robots as the cost proxy) so that the pool ends together
    by_id = {r.row_id: r for r in rows}
    tasks.sort(key=lambda t: -by_id[t.row_id].max_sim_time_s * by_id[t.row_id].n_robots)
    return SuitePlan(rows, n_trials, run_of, hashes, tasks, skipped, peak, configs, scene_fps)


def load_row_metrics(out_dir: str, plan: SuitePlan, row: PaperRow) -> tuple[list[dict], int]:
    """The metrics dicts of a row's completed trials (hash-checked) and the number of failed trials."""
    if not row.runnable:
        return [], 0
    owner = plan.run_of[row.row_id]
    out, failed = [], 0
    configs = plan.configs.get(row.row_id)
    for k, h in enumerate(plan.hashes[row.row_id]):
        d = trial_dir(out_dir, owner, k)
        if trial_done(d, h, configs[k] if configs else None, plan.scene_fps.get(row.row_id)):
            with open(os.path.join(d, "metrics.json")) as fh:
                m = json.load(fh)
            tl = os.path.join(d, "timeline.json")
            if "timeline" not in m and os.path.isfile(tl):
                with open(tl) as fh:
                    m["timeline"] = json.load(fh)
            m["_trial_dir"] = d
            out.append(m)
        elif os.path.isfile(os.path.join(d, "error.txt")):
            failed += 1
    return out, failed


# ---------------------------------------------------------------------------
# aggregation


def trial_values(m: dict) -> dict[str, float]:
    """The :data:`METRICS` of one metrics.json (time gain excluded: it needs the reference)."""
    def num(x):
        return float(x) if isinstance(x, (int, float)) and x is not None else float("nan")

    path = m.get("path_length_m")
    data_b = m.get("data_exchanged_bytes")
    return {
        "path_length_m": num(path.get("total") if isinstance(path, dict) else path),
        "completion_time_s": num(m.get("completion_time_s")),
        "coverage_pct": num(m.get("coverage_pct")),
        "err_mean_cm": num(m.get("err_mean_cm")),
        "err_std_cm": num(m.get("err_std_cm")),
        "rmse_cm": num(m.get("rmse_cm")),
        "data_gb": num(data_b) / BYTES_PER_GB if isinstance(data_b, (int, float)) else float("nan"),
        "bandwidth_mbps": num(m.get("bandwidth_mbps")),
        "wall_time_s": num(m.get("wall_time_s")),
        "mesh_clearance_m": num((m.get("gt_clearance") or {}).get("min_distance_m")),
        "robot_separation_m": num((m.get("robot_separation") or {}).get("min_distance_m")),
        "robot_contact_s": num((m.get("robot_separation") or {}).get("contact_s")),
    }


@dataclass(frozen=True)
class Stat:
    """Mean, sample standard deviation (ddof = 1; NaN for one value) and count of the finite values."""

    mean: float
    std: float
    n: int

    @staticmethod
    def of(values) -> "Stat":
        v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
        if len(v) == 0:
            return Stat(float("nan"), float("nan"), 0)
        return Stat(float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else float("nan"), int(len(v)))


@dataclass
class RowResult:
    """The aggregated trials of one row."""

    row: PaperRow
    stats: dict  # metric key -> Stat
    n_trials: int  # trials with results
    n_finished: int
    n_capped: int
    n_failed: int
    n_expected: int
    trial_dirs: list


def gains_pct(values, reference_values) -> list[float]:
    """Per-value gains ``100 (1 - x / mean(reference))``; empty if the reference has no finite mean."""
    ref = Stat.of(reference_values).mean
    if not (math.isfinite(ref) and ref > 0):
        return []
    return [100.0 * (1.0 - x / ref) for x in values if math.isfinite(x)]


def effective_time_path(m: dict, coverage_pct: float | None) -> tuple[float, float]:
    """``(time_s, path_m)`` a gain compares: a finished trial's completion time and path; a capped
    trial's time and path when it first reached ``coverage_pct`` (NaN if it never did).

    A capped trial's completion time is the cap, itself a multiple of the paper's time: gains of caps
    would only restate the paper's ratios."""
    if m.get("finished"):
        v = trial_values(m)
        return v["completion_time_s"], v["path_length_m"]
    return to_paper_coverage(m.get("timeline") or m.get("coverage_timeline"), coverage_pct)


def aggregate_row(row: PaperRow, metrics: list[dict], reference_metrics: list[dict] | None = None,
                  n_failed: int = 0, n_expected: int | None = None,
                  reference_row: PaperRow | None = None) -> RowResult:
    """Mean / std of every metric over a row's trials; the time gain against ``reference_metrics``
    (:func:`effective_time_path`, capped reference trials at ``reference_row``'s paper coverage)."""
    per_trial = [trial_values(m) for m in metrics]
    for t, m in zip(per_trial, metrics):
        t["time_to_paper_coverage_s"], t["path_to_paper_coverage_m"] = to_paper_coverage(
            m.get("timeline") or m.get("coverage_timeline"), row.paper.get("coverage_pct"))
    stats = {k: Stat.of([t[k] for t in per_trial]) for k in METRIC_KEYS if k != "time_gain_pct"}
    if row.reference is not None and reference_metrics:
        times = [effective_time_path(m, row.paper.get("coverage_pct"))[0] for m in metrics]
        ref_cov = (reference_row.paper.get("coverage_pct") if reference_row is not None
                   else row.paper.get("coverage_pct"))
        ref_times = [effective_time_path(m, ref_cov)[0] for m in reference_metrics]
        stats["time_gain_pct"] = Stat.of(gains_pct(times, ref_times))
    else:
        stats["time_gain_pct"] = Stat(float("nan"), float("nan"), 0)
    finished = sum(1 for m in metrics if m.get("finished"))
    return RowResult(row, stats, len(metrics), finished, len(metrics) - finished, n_failed,
                     len(metrics) + n_failed if n_expected is None else n_expected,
                     [m.get("_trial_dir") for m in metrics])


def aggregate_table_v(cell: TableVCell, nnb_metrics: list[dict], tsga_metrics: list[dict],
                      coverage_pct: float | None = None) -> dict[str, Stat]:
    """Table V's gains of one cell: ``100 (1 - X_TSGA / mean(X_NNB))`` over the TSGA trials.

    ``X`` is :func:`effective_time_path` at ``coverage_pct`` (the lower of the two rows' paper
    coverages, so both planners are measured at one level).

    ``coverage_diff_pts`` (ours): each TSGA trial's coverage minus the NNB trials' mean, both at the
    earliest cap of the capped trials (:func:`coverage_at_s`; the final coverages when every trial
    finished).  The caps are multiples of each row's paper time (NNB's is the longer), so coverages
    "at the cap" compare different mission lengths: measured on the Powerplant, 3 UAVs, three seeds,
    NNB 86.9 % at its 34' cap against TSGA 85.3 % at 31', but 78.8 vs 84.4 % both at 30'."""
    nnb = [effective_time_path(m, coverage_pct) for m in nnb_metrics]
    tsga = [effective_time_path(m, coverage_pct) for m in tsga_metrics]
    ends = [float(m["completion_time_s"]) for m in list(nnb_metrics) + list(tsga_metrics)
            if not m.get("finished") and isinstance(m.get("completion_time_s"), (int, float))]
    t_common = min(ends) if ends else math.inf
    nnb_cov = [c for c in (coverage_at_s(m, t_common) for m in nnb_metrics) if math.isfinite(c)]
    tsga_cov = [c for c in (coverage_at_s(m, t_common) for m in tsga_metrics) if math.isfinite(c)]
    diffs = [c - float(np.mean(nnb_cov)) for c in tsga_cov] if nnb_cov else []
    return {
        "path_length_gain_pct": Stat.of(gains_pct([p for _, p in tsga], [p for _, p in nnb])),
        "completion_time_gain_pct": Stat.of(gains_pct([t for t, _ in tsga], [t for t, _ in nnb])),
        "coverage_diff_pts": Stat.of(diffs),
    }


# ---------------------------------------------------------------------------
# writers


def _fmt(key: str, x: float, signed: bool = False) -> str:
    if x is None or not math.isfinite(x):
        return "—"
    if key in ("completion_time_s", "time_to_paper_coverage_s"):
        return format_min_s(x, signed)
    if key in ("data_gb",):
        return f"{x:+.3f}" if signed else f"{x:.3f}"
    if key in ("path_length_m", "path_to_paper_coverage_m", "wall_time_s", "robot_contact_s"):
        return f"{x:+.1f}" if signed else f"{x:.1f}"
    return f"{x:+.2f}" if signed else f"{x:.2f}"


def format_cell(key: str, stat: Stat | None, paper: float | None, runnable: bool = True, n_trials: int = 0) -> str:
    """``ours ± std (paper) Δ`` of one table cell; missing parts say so.

    ``n_trials`` is how many trials the row has: with trials but no value (an evaluation with no
    reconstructed inlier has no error statistics) the cell says ``n/a``, without trials ``not run``.
    """
    paper_s = f"({_fmt(key, paper)})" if paper is not None else "(—)"
    if not runnable:
        return f"not run (other method) {paper_s}"
    if stat is None or stat.n == 0:
        if key == "time_gain_pct":
            return f"— {paper_s}"
        if key in _PAPER_PEER and n_trials:
            return f"not reached {paper_s}"
        return f"n/a {paper_s}" if n_trials else f"not run {paper_s}"
    std = "" if not math.isfinite(stat.std) else (
        f" ± {stat.std:.0f} s" if key in ("completion_time_s", "time_to_paper_coverage_s")
        else f" ± {_fmt(key, stat.std)}")
    ours = f"{_fmt(key, stat.mean)}{std}"
    delta = f" Δ {_fmt(key, stat.mean - paper, signed=True)}" if paper is not None else ""
    return f"{ours} {paper_s}{delta}"


def csv_records(results: dict[str, RowResult], v_results: dict[str, dict]) -> list[dict]:
    """One record per (row, metric) and per (Table V cell, gain)."""
    recs = []
    units = {k: u for k, _, u in METRICS}
    for res in results.values():
        r = res.row
        for key in METRIC_KEYS:
            st = res.stats.get(key)
            paper = paper_value(r.paper, key)
            mean = st.mean if st else float("nan")
            recs.append({"table": r.table, "row_id": r.row_id, "scene": r.scene, "column": r.column,
                         "n_robots": r.n_robots, "arch": r.arch, "planner": r.planner, "noise": r.noise,
                         "drift": r.drift, "lambda_tc": r.lambda_tc, "lambda_ic": r.lambda_ic,
                         "metric": key, "unit": units[key], "n": st.n if st else 0, "mean": mean,
                         "std": st.std if st else float("nan"), "paper": paper,
                         "delta": (mean - paper) if paper is not None and math.isfinite(mean) else None,
                         "n_finished": res.n_finished, "n_capped": res.n_capped, "n_failed": res.n_failed,
                         "n_expected": res.n_expected})
    for cell_id, (cell, stats) in v_results.items():
        for key, _ in GAIN_METRICS:
            st = stats.get(key)
            paper = cell.paper.get(key)
            mean = st.mean if st else float("nan")
            recs.append({"table": "V", "row_id": cell_id, "scene": cell.scene, "column": f"{cell.n_robots}",
                         "n_robots": cell.n_robots, "arch": "centralized", "planner": "tsga-vs-nnb",
                         "noise": True, "drift": False, "lambda_tc": None, "lambda_ic": None, "metric": key,
                         "unit": "%", "n": st.n if st else 0, "mean": mean, "std": st.std if st else float("nan"),
                         "paper": paper,
                         "delta": (mean - paper) if paper is not None and math.isfinite(mean) else None,
                         "n_finished": None, "n_capped": None, "n_failed": None, "n_expected": None})
    return recs


def write_results_csv(path: str, results: dict[str, RowResult], v_results: dict[str, dict]) -> None:
    recs = csv_records(results, v_results)
    fields = ["table", "row_id", "scene", "column", "n_robots", "arch", "planner", "noise", "drift", "lambda_tc",
              "lambda_ic", "metric", "unit", "n", "mean", "std", "paper", "delta", "n_finished", "n_capped",
              "n_failed", "n_expected"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for rec in recs:
            w.writerow({k: ("" if v is None or (isinstance(v, float) and not math.isfinite(v)) else v)
                        for k, v in rec.items()})


_TABLE_TITLES = {
    "III": "Table III — numerical experiments (Powerplant, SoL, CB)",
    "IV": "Table IV — penalty terms and path lengths (single UAV)",
    "VII": "Table VII — ground robots (test arena, parking lot), odometry drift on",
    SENSITIVITY_TABLE: "Sensitivity (ours, not a paper table) — W_th and the depth-frame rate on the Powerplant; "
                       "paper values: Table III",
}


def _markdown_block(rows: list[PaperRow], results: dict[str, RowResult], title: str) -> list[str]:
    unit_word = "UAV" if rows and rows[0].table != "VII" else "robot"
    header = ["Metric"] + [f"{r.n_robots} {unit_word}{'' if r.n_robots == 1 else 's'} · {r.column}" for r in rows]
    lines = [f"**{title}**", "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for key, label, _ in METRICS:
        cells = [label]
        for r in rows:
            res = results.get(r.row_id)
            cells.append(format_cell(key, res.stats.get(key) if res else None, paper_value(r.paper, key),
                                     r.runnable, res.n_trials if res else 0))
        lines.append("| " + " | ".join(cells) + " |")
    cells = ["Trials finished / capped / failed"]
    for r in rows:
        res = results.get(r.row_id)
        cells.append("—" if not r.runnable else
                     (f"{res.n_finished} / {res.n_capped} / {res.n_failed} of {res.n_expected}" if res else "not run"))
    lines.append("| " + " | ".join(cells) + " |")
    notes = [f"- `{r.row_id}`: {r.note}" for r in rows if r.note]
    if notes:
        lines += [""] + notes
    return lines + [""]


def render_markdown(rows: list[PaperRow], results: dict[str, RowResult], v_results: dict[str, tuple],
                    header_lines: list[str]) -> str:
    """results.md: per table and scene, one column per paper column, ``ours ± std (paper) Δ`` per cell."""
    out = ["# fleetscan vs the paper (Tables III, IV, V, VII)", ""] + header_lines + [
        "", "Cells: `ours mean ± std (paper) Δ ours − paper`; times as min'sec\" with the std in seconds. "
            "Time gain is w.r.t. the single-robot reference of the scene ([6]* in Table III; in the "
            "sensitivity table, the single UAV at the same W_th). "
            "Capped trials count with the cap as their completion time in the completion-time cells; in the "
            "time gains (and Table V) a capped trial counts the time and path at which it first reached the "
            "paper's coverage (its own row's, Table V: the lower of the two rows'), the finished ones their "
            "completion time.", ""]
    for table in ("III", "IV", "VII", SENSITIVITY_TABLE):
        t_rows = [r for r in rows if r.table == table]
        if not t_rows:
            continue
        out += [f"## {_TABLE_TITLES[table]}", ""]
        for scene in dict.fromkeys(r.scene for r in t_rows):
            out += _markdown_block([r for r in t_rows if r.scene == scene], results, scene)
        if table == "III" and v_results:
            out += ["## Table V — centralized TSGA vs NNB (derived from Table III)", "",
                    "| Gain | " + " | ".join(f"{c.scene} · {c.n_robots} UAVs" for c, _ in v_results.values()) + " |",
                    "|" + "---|" * (1 + len(v_results))]
            def ran(row_id):
                res = results.get(row_id)
                return res is not None and res.n_finished + res.n_capped > 0

            for key, label in GAIN_METRICS:
                cells = [label]
                for c, st in v_results.values():
                    if st[key].n == 0 and ran(c.nnb_row) and ran(c.tsga_row):
                        # both rows ran, but a trial never reached the common coverage level
                        cells.append(f"not reached ({_fmt(key, c.paper.get(key))})")
                    else:
                        cells.append(format_cell(key, st.get(key), c.paper.get(key), n_trials=st[key].n))
                out.append("| " + " | ".join(cells) + " |")
            out += ["", "Gain per TSGA trial: 100 (1 − X_TSGA / mean X_NNB). Coverage difference per TSGA trial: its "
                    "coverage minus the NNB trials' mean, both at the earliest cap of the two rows (the caps are "
                    "multiples of each row's paper time, NNB's the longer).", ""]
    return "\n".join(out) + "\n"


# ---------------------------------------------------------------------------
# plots


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_COLORS = {"single": "0.3", "centralized (TSGA)": "tab:blue", "centralized (NNB)": "tab:orange",
           "distributed (dist-TSGA)": "tab:green"}


def _team_series(rows: list[PaperRow], results: dict[str, RowResult], scene: str, key: str):
    """label -> [(n, ours mean, ours std, paper)] for a scene; the scene's reference row starts every line."""
    s_rows = [r for r in rows if r.scene == scene and r.table in ("III", "VII") and r.runnable]
    refs = {r.reference for r in s_rows if r.reference}
    series: dict[str, list] = {}
    for r in s_rows:
        if r.row_id in refs or r.n_robots == 1:
            continue
        res = results.get(r.row_id)
        st = res.stats[key] if res else Stat(float("nan"), float("nan"), 0)
        series.setdefault(r.team_label, []).append((r.n_robots, st.mean, st.std, r.paper.get(key)))
    for ref_id in refs:
        ref = next((r for r in rows if r.row_id == ref_id), None)
        if ref is None:
            continue
        res = results.get(ref_id)
        st = res.stats[key] if res else Stat(float("nan"), float("nan"), 0)
        for lab in series:
            series[lab].insert(0, (1, st.mean, st.std, ref.paper.get(key)))
    return {k: sorted(v) for k, v in series.items()}


def plot_team_size(path: str, rows: list[PaperRow], results: dict[str, RowResult]) -> bool:
    """Completion time and coverage vs team size per architecture and scene (ours solid, paper dashed)."""
    scenes = [s for s in dict.fromkeys(r.scene for r in rows if r.table in ("III", "VII"))
              if _team_series(rows, results, s, "completion_time_s")]
    if not scenes:
        return False
    plt = _plt()
    fig, axes = plt.subplots(2, len(scenes), figsize=(4.2 * len(scenes), 7), squeeze=False)
    for j, scene in enumerate(scenes):
        for i, (key, ylabel, scale) in enumerate([("completion_time_s", "completion time [min]", 1 / 60.0),
                                                  ("coverage_pct", "surface coverage [%]", 1.0)]):
            ax = axes[i][j]
            for lab, pts in _team_series(rows, results, scene, key).items():
                n = np.array([p[0] for p in pts], float)
                mean = np.array([p[1] for p in pts], float) * scale
                std = np.nan_to_num(np.array([p[2] for p in pts], float) * scale)
                paper = np.array([np.nan if p[3] is None else p[3] for p in pts], float) * scale
                c = _COLORS.get(lab, None)
                ax.errorbar(n, mean, yerr=std, marker="o", color=c, label=f"ours {lab}", capsize=3)
                ax.plot(n, paper, "--", marker="s", mfc="none", color=c, label=f"paper {lab}")
            ax.set_xlabel("team size")
            ax.set_ylabel(ylabel)
            ax.set_title(scene)
            ax.grid(alpha=0.3)
        axes[0][j].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _bar_plot(path: str, rows: list[PaperRow], results: dict[str, RowResult], keys: list[tuple[str, str, float]],
              title: str) -> bool:
    rows = [r for r in rows if r.runnable and r.row_id in results and r.table in ("III", "VII")]
    if not rows:
        return False
    plt = _plt()
    fig, axes = plt.subplots(len(keys), 1, figsize=(max(6, 0.7 * len(rows) + 2), 3.2 * len(keys)), squeeze=False)
    x = np.arange(len(rows))
    for ax, (key, ylabel, scale) in zip(axes[:, 0], keys):
        st = [results[r.row_id].stats[key] for r in rows]
        ours = np.array([s.mean for s in st]) * scale
        err = np.nan_to_num(np.array([s.std for s in st]) * scale)
        paper = np.array([r.paper.get(key, np.nan) for r in rows], float) * scale
        ax.bar(x - 0.2, ours, 0.4, yerr=err, capsize=2, label="ours", color="tab:blue")
        ax.bar(x + 0.2, paper, 0.4, label="paper", color="0.7")
        ax.set_ylabel(ylabel)
        ax.grid(axis="y", alpha=0.3)
        ax.set_xticks(x, [r.row_id for r in rows], rotation=60, ha="right", fontsize=7)
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def plot_timeline(path: str, rows: list[PaperRow], results: dict[str, RowResult]) -> bool:
    """Coverage and team path length over simulated time, first trial of each row."""
    series = []
    for r in rows:
        res = results.get(r.row_id)
        if not res or not res.trial_dirs:
            continue
        tl_path = os.path.join(res.trial_dirs[0], "timeline.json")
        if os.path.isfile(tl_path):
            with open(tl_path) as fh:
                tl = json.load(fh)
            if tl:
                series.append((r.row_id, tl))
    if not series:
        return False
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    for rid, tl in series:
        t = np.array([e["t_s"] for e in tl], float) / 60.0
        axes[0].plot(t, [e["coverage_pct"] for e in tl], label=rid, lw=1)
        axes[1].plot(t, [e["path_m"] for e in tl], label=rid, lw=1)
    axes[0].set_ylabel("surface coverage [%]")
    axes[1].set_ylabel("team path length [m]")
    for ax in axes:
        ax.set_xlabel("simulated time [min]")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6)
    fig.suptitle("coverage over time, first trial per row")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_plots(out_dir: str, rows: list[PaperRow], results: dict[str, RowResult]) -> list[str]:
    """Every plot that has data; returns the written paths."""
    pdir = os.path.join(out_dir, "plots")
    os.makedirs(pdir, exist_ok=True)
    written = []
    jobs = [
        ("team_size.png", lambda p: plot_team_size(p, rows, results)),
        ("path_length.png", lambda p: _bar_plot(p, rows, results, [("path_length_m", "team path length [m]", 1.0)],
                                                 "cumulative path length per row")),
        ("bandwidth.png", lambda p: _bar_plot(p, rows, results, [("bandwidth_mbps", "bandwidth [Mb/s]", 1.0),
                                                                ("data_gb", "data exchanged [GB]", 1.0)],
                                               "data exchange per architecture")),
        ("timeline.png", lambda p: plot_timeline(p, rows, results)),
    ]
    for name, fn in jobs:
        p = os.path.join(pdir, name)
        if fn(p):
            written.append(p)
    fdir = os.path.join(out_dir, "figures")
    os.makedirs(fdir, exist_ok=True)
    for r in rows:
        res = results.get(r.row_id)
        if res and res.trial_dirs:
            src = os.path.join(res.trial_dirs[0], "paths.png")
            if os.path.isfile(src):
                dst = os.path.join(fdir, f"paths_{r.row_id}.png")
                shutil.copyfile(src, dst)
                written.append(dst)
    return written


# ---------------------------------------------------------------------------
# the suite


def _bench_meta(trial_dir_path: str | None) -> dict:
    try:
        with open(os.path.join(trial_dir_path, "bench_trial.json")) as fh:
            return json.load(fh)
    except (OSError, TypeError, ValueError):
        return {}


def collect_results(out_dir: str, plan: SuitePlan) -> tuple[dict[str, RowResult], dict[str, tuple]]:
    """Aggregate every row of ``plan`` from the trial outputs on disk, and the Table V cells they allow."""
    raw = {r.row_id: load_row_metrics(out_dir, plan, r) for r in plan.rows}
    by_id = {r.row_id: r for r in plan.rows}
    results: dict[str, RowResult] = {}
    for r in plan.rows:
        metrics, failed = raw[r.row_id]
        if not r.runnable:
            continue
        ref = raw.get(r.reference, ([], 0))[0] if r.reference else None
        results[r.row_id] = aggregate_row(r, metrics, ref, failed, plan.n_trials, reference_row=by_id.get(r.reference))
    v_results = {}
    for cell in table_v_cells():
        if cell.nnb_row in by_id and cell.tsga_row in by_id:
            covs = [c for c in (by_id[cell.nnb_row].paper.get("coverage_pct"),
                                by_id[cell.tsga_row].paper.get("coverage_pct")) if c is not None]
            v_results[cell.cell_id] = (cell, aggregate_table_v(cell, raw[cell.nnb_row][0], raw[cell.tsga_row][0],
                                                               min(covs) if covs else None))
    return results, v_results


def run_suite(rows: list[PaperRow], out_dir: str, *, n_trials: int, scene_paths: dict[str, str] | None = None,
              config_file: str | None = None, jobs: int | None = None, engine: str = "local",
              scheduler: str | None = None, force: bool = False, execute: bool = True,
              header_lines: list[str] | None = None) -> dict:
    """Plan, run (what is not done yet), aggregate and write every output of a suite.

    Returns
    -------
    summary : dict
        ``planned, skipped, ran, failed, workers, wall_s, outputs`` and the failed trials' errors.
    """
    if engine not in ("local", "dask"):
        raise ConfigError(f"--engine must be local or dask, got {engine!r}")
    os.makedirs(out_dir, exist_ok=True)
    t0 = time.perf_counter()
    plan = plan_suite(rows, n_trials, out_dir, scene_paths, config_file, force)
    workers = worker_count(jobs, len(plan.tasks), plan.peak_memory_mb, available_memory_mb())
    n_total = sum(1 for r in rows if r.runnable and plan.run_of[r.row_id] == r.row_id) * n_trials
    log.info("%d trials in %d rows: %d done already, %d to run on %d %s worker(s) (peak memory estimate %.0f MB)",
             n_total, len(rows), plan.skipped, len(plan.tasks), workers, engine, plan.peak_memory_mb)
    outcomes: list[dict] = []

    def on_outcome(o: dict) -> None:
        outcomes.append(o)
        if o["status"] == "ran":
            log.info("[%d/%d] %s trial %d: %s, coverage %.1f %%, %.0f sim-s in %.0f s wall", len(outcomes),
                     len(plan.tasks), o["row_id"], o["trial"], "finished" if o["finished"] else "capped",
                     o["coverage_pct"] if o["coverage_pct"] is not None else float("nan"),
                     o["completion_time_s"], o["wall_s"])
        else:
            log.warning("[%d/%d] %s trial %d FAILED: %s", len(outcomes), len(plan.tasks), o["row_id"], o["trial"],
                        o.get("error"))

    if execute and plan.tasks:
        if engine == "local":
            run_tasks_local(plan.tasks, workers, on_outcome)
        else:
            run_tasks_dask(plan.tasks, scheduler, workers, on_outcome)
    results, v_results = collect_results(out_dir, plan)
    wall = time.perf_counter() - t0
    header = list(header_lines or []) + [
        f"- trials per row: {n_trials}; this invocation ran {sum(o['status'] == 'ran' for o in outcomes)} trial(s), "
        f"skipped {plan.skipped} done, {sum(o['status'] == 'failed' for o in outcomes)} failed; "
        f"{workers} {engine} worker(s); wall time {wall:.0f} s"]
    code_now = code_fingerprint()
    stale = sum(1 for res in results.values() for d in res.trial_dirs
                if _bench_meta(d).get("code_fingerprint") != code_now)
    header.append(f"- mission code {code_now}" + (f"; **{stale} aggregated trial(s) ran on other code** "
                                                   "(`--force` reruns them)" if stale else
                                                   "; every aggregated trial ran on it"))
    shared = [f"`{rid}` uses the runs of `{own}` (identical mission)" for rid, own in plan.run_of.items()
              if rid != own]
    if shared:
        header.append("- " + "; ".join(shared))
    write_results_csv(os.path.join(out_dir, "results.csv"), results, v_results)
    with open(os.path.join(out_dir, "results.md"), "w") as fh:
        fh.write(render_markdown(rows, results, v_results, header))
    written = write_plots(out_dir, rows, results)
    return {"planned": n_total, "skipped": plan.skipped, "ran": sum(o["status"] == "ran" for o in outcomes),
            "failed": sum(o["status"] == "failed" for o in outcomes), "workers": workers, "wall_s": wall,
            "errors": [o for o in outcomes if o["status"] == "failed"],
            "outputs": [os.path.join(out_dir, "results.md"), os.path.join(out_dir, "results.csv")] + written}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleetscan bench paper",
                                 description="the paper's Tables III, IV, V and VII: missions, statistics, plots")
    ap.add_argument("--out", required=True, help="output directory (runs/, results.md, results.csv, plots/)")
    ap.add_argument("--scene", action="append", metavar="SCENE=PATH",
                    help="use a mesh for a table's scene with that scene's parameters, "
                         "e.g. powerplant=../shared/scenes/powerplant.ply (repeatable)")
    ap.add_argument("--trials", type=int, default=10, help="trials per row, seeds 0..N-1 (default 10)")
    ap.add_argument("--quick", action="store_true", help="one trial of a reduced set (minutes; for CI)")
    ap.add_argument("--only", action="append", metavar="TABLE_OR_GLOB",
                    help="a table (III, IV, V, VII; S: our W_th sensitivity rows, not run otherwise) or a "
                         "row-id glob such as 'VII-parking-*' (repeatable)")
    ap.add_argument("--jobs", type=int, help="local worker processes (default: cores, bounded by memory)")
    ap.add_argument("--engine", choices=("local", "dask"), default="local",
                    help="local process pool (default) or a dask.distributed cluster")
    ap.add_argument("--scheduler", help="--engine dask: scheduler address (default: a local dask cluster)")
    ap.add_argument("--config", help="mission config file (TOML/YAML) applied to every row before the row's values")
    ap.add_argument("--force", action="store_true", help="rerun trials whose results exist")
    ap.add_argument("--report-only", action="store_true", help="run nothing: aggregate what exists")
    ap.add_argument("--list", action="store_true", help="print the selected rows and exit")
    return ap


def paper_main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
    if args.scheduler and args.engine != "dask":
        raise ConfigError("--scheduler needs --engine dask")
    base = quick_rows() if args.quick else paper_rows()
    rows = select_rows(base, args.only)
    scene_paths = parse_scene_overrides(args.scene, {r.scene for r in paper_rows()})
    n_trials = 1 if args.quick else args.trials
    if args.list:
        for r in (rows if args.only else base):
            print(f"{r.row_id:<34} table {r.table:<4} {r.scene:<10} {r.n_robots} x {r.arch:<11} {r.planner:<4} "
                  f"noise {'on ' if r.noise else 'off'} drift {'on ' if r.drift else 'off'} "
                  f"cap {r.max_sim_time_s:.0f} s" + ("" if r.runnable else "  (paper only)")
                  + (f"  ({_sensitivity_knob(r)}; only with --only {SENSITIVITY_TABLE})"
                     if r.table == SENSITIVITY_TABLE and not args.only else ""))
        return 0
    header = [f"- command: `fleetscan bench paper {' '.join(argv or [])}`",
              "- scenes: " + ", ".join(f"{k} = {scene_paths.get(k, 'built-in procedural')}"
                                        for k in dict.fromkeys(r.scene for r in rows))]
    if args.quick:
        header.append("- **quick set**: reduced configurations and short caps; the paper's values are shown for "
                      "orientation only")
    summary = run_suite(rows, args.out, n_trials=n_trials, scene_paths=scene_paths, config_file=args.config,
                        jobs=args.jobs, engine=args.engine, scheduler=args.scheduler, force=args.force,
                        execute=not args.report_only, header_lines=header)
    print(json.dumps({k: v for k, v in summary.items() if k != "errors"}, indent=1))
    for e in summary["errors"]:
        print(f"failed: {e['row_id']} trial {e['trial']}: {e.get('error')}", file=sys.stderr)
    return 1 if summary["failed"] else 0


__all__ = [
    "METRICS", "GAIN_METRICS", "PaperRow", "TableVCell", "TrialTask", "SuitePlan", "RowResult", "Stat",
    "paper_rows", "quick_rows", "table_v_cells", "select_rows", "parse_scene_overrides", "paper_time_s",
    "format_min_s", "plan_suite", "run_trial", "run_suite", "aggregate_row", "aggregate_table_v", "gains_pct",
    "trial_values", "render_markdown", "write_results_csv", "write_plots", "estimate_trial_memory_mb",
    "worker_count", "paper_main",
]
