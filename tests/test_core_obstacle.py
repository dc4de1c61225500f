"""Distributed ObstacleCheck: newly seen surface stops the robot, also while it is still in the open patch."""

import numpy as np

from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
from fleetscan.agent.events import StopMotion
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import TsdfMap
from fleetscan.common.config import PlannerConfig, RobotConfig, TsdfConfig

SPEC = GridSpec.covering((0.0, 0.0, 0.0), (6.0, 2.0, 2.0), 0.25)
TCFG = TsdfConfig(voxel_m=0.25)


class _Planner:
    """The calls _path_checks makes of a MissionPlanner."""

    config = PlannerConfig()

    def obstacle_weight(self, w_th):
        return min(self.config.obstacle_min_weight, w_th)

    def obstacle_max_phi_m(self, voxel_m):
        return self.config.obstacle_max_phi_vox * voxel_m

    def still_ise(self, tmap, idx):
        return np.ones(len(idx), dtype=bool)


def _core_with_path(frames_per_patch=5):
    core = RobotCore(AgentConfig(robot_id=1, arch="distributed"), {1: RobotConfig()}, planner=_Planner(),
                     patch_map=PatchMap(1, TsdfMap(SPEC, TCFG), frames_per_patch=frames_per_patch))
    core.position_W = np.array([0.5, 1.0, 1.0])
    wps = np.array([[0.5, 1.0, 1.0], [5.5, 1.0, 1.0]])
    core.path = _ActivePath(3, wps, np.array([-1, 7]), np.zeros(2), np.zeros(2))
    return core


def _surface(tmap, weight):
    """A faint wall across the path at x = 3 m (phi < 0 in a 1-voxel slab)."""
    i = SPEC.world_to_index(np.array([[3.0, 1.0, 1.0]]))[0][0]
    tmap.tsdf[i, :, :] = -0.05
    tmap.weight[i, :, :] = weight


def test_surface_only_in_the_open_patch_stops_the_robot():
    core = _core_with_path()
    assert not any(isinstance(c, StopMotion) for c in core._path_checks(1.0))
    _surface(core.patches.current, 0.02)  # seen once at grazing angles: below W_th, not yet in a closed patch
    cmds = core._path_checks(2.0)
    assert any(isinstance(c, StopMotion) for c in cmds)
    assert core.path is None and core.stats.obstacle_stops == 1


def test_faint_surface_in_the_closed_patches_stops_the_robot_too():
    core = _core_with_path()
    _surface(core.patches.fused, 0.02)
    assert any(isinstance(c, StopMotion) for c in core._path_checks(2.0))


def test_surface_below_the_obstacle_weight_does_not():
    core = _core_with_path()
    _surface(core.patches.current, 0.001)
    assert not any(isinstance(c, StopMotion) for c in core._path_checks(2.0))
    assert core.path is not None
