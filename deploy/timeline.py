"""Coverage over time of an in-process mission (for the paper's coverage-vs-time plots).

The mission loop reports every tick through its ``progress(now_s, info)``
callback; :class:`CoverageTimeline` wraps that callback and, every
``every_s`` simulated seconds, meshes the mission's current global map (the
base station's map, or the fusion of every robot's patches) and evaluates it
against the ground truth, exactly as the final evaluation does.  Opt-in
(``fleetscan run --coverage-every S``): each sample costs one meshing and one
GT distance query (about 1-3 s of wall time on the Powerplant at 0.3 m).
"""

from __future__ import annotations

import time


class CoverageTimeline:
    """Samples ``(t_s, coverage_pct, rmse_cm, path_m)`` during a mission.

    Parameters
    ----------
    cfg : MissionConfig
    scene : Scene
    every_s : float
        Simulated seconds between samples (> 0).
    """

    def __init__(self, cfg, scene, every_s: float) -> None:
        from fleetscan.common.errors import ConfigError

        if not (every_s > 0):
            raise ConfigError(f"--coverage-every must be > 0 s, got {every_s}")
        self.cfg = cfg
        self.scene = scene
        self.every_s = float(every_s)
        self.mission = None
        self.rows: list[dict] = []
        self.wall_s = 0.0
        self._next_s = self.every_s
        self._gt = None

    def ground_truth(self):
        """The scene's GroundTruth, built on first use and kept (the final evaluation reuses it)."""
        if self._gt is None:
            from fleetscan.deploy.run import mission_ground_truth

            self._gt = mission_ground_truth(self.cfg, self.scene)
        return self._gt

    def sample(self, now_s: float, info: dict) -> dict:
        """Evaluate the mission's current map now (also usable directly)."""
        from fleetscan.agent.mapping.mesh import extract_mesh
        from fleetscan.sims.evaluation import default_e_max, evaluate

        t0 = time.perf_counter()
        # without closing the robots' open patches: a sample must not change the mission
        fmap = self.mission.current_map()
        e_max = self.cfg.eval.e_max_m or default_e_max(self.cfg.tsdf.voxel_m)
        ev = evaluate(self.ground_truth(), extract_mesh(fmap, self.cfg.tsdf.mesh_min_weight), e_max)
        row = {"t_s": float(now_s), "coverage_pct": float(ev.coverage_pct), "rmse_cm": ev.rmse_cm,
               "path_m": float(info.get("path_m", 0.0)), "n_ises": info.get("n_ises")}
        self.rows.append(row)
        self.wall_s += time.perf_counter() - t0
        return row

    def wrap(self, progress):
        """A ``progress(now_s, info)`` callback that samples on schedule, then calls ``progress``."""
        def on_progress(now_s, info):
            if self.mission is not None and now_s + 1e-9 >= self._next_s:
                self.sample(now_s, info)
                while self._next_s <= now_s + 1e-9:
                    self._next_s += self.every_s
            if progress is not None:
                progress(now_s, info)
        return on_progress
