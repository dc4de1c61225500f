"""Distributed ObstacleCheck: newly seen surface stops the robot, also while it is still in the open patch."""

import numpy as np

from fleetscan.agent.core import AgentConfig, RobotCore, _ActivePath
from fleetscan.agent.events import StopMotion
from fleetscan.agent.mapping.grid import GridSpec
from fleetscan.agent.mapping.patches import PatchMap
from fleetscan.agent.mapping.tsdf import TsdfMap, TsdfWindow
from fleetscan.agent.planning.pipeline import MissionPlanner
from fleetscan.common.config import PlannerConfig, RobotConfig, TsdfConfig

SPEC = GridSpec.covering((0.0, 0.0, 0.0), (6.0, 2.0, 2.0), 0.25)
TCFG = TsdfConfig(voxel_m=0.25)


class _Planner:
    """The calls _path_checks makes of a MissionPlanner."""

    config = PlannerConfig()
    # the planner's own rule, not a copy of it
    motion_rule = MissionPlanner.motion_rule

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
    if isinstance(tmap, TsdfWindow):
        # the open patch is a window of the lattice: make it hold the slab, then write at its own index
        tmap.ensure((i, 0, 0), (i + 1,) + SPEC.shape[1:])
        i -= int(tmap.lo_index[0])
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


def test_a_path_cut_short_by_the_redundancy_check_goes_on_from_where_the_robot_is():
    """A teammate reaches our third viewpoint first: the path is cut before it, and the body is told to go
    on from the waypoint it was heading for (it was restarted at waypoint 0 and flew back over the path)."""
    from fleetscan.agent.events import FollowPath

    core = _core_with_path()
    wps = np.array([[0.5, 1.0, 1.0], [1.5, 1.0, 1.0], [2.5, 1.0, 1.0], [3.5, 1.0, 1.0], [4.5, 1.0, 1.0]])
    keys = np.array([-1, 11, 12, 13, 14])
    core.path = _ActivePath(3, wps, keys, np.zeros(5), np.array([0.0, 10.0, 20.0, 30.0, 40.0]))
    core.next_waypoint = 2
    core.peer_paths = {2: (np.array([14]), np.array([5.0]))}  # the teammate is there long before us
    cmds = core._apply_redundancy(1.0)
    follow = [c for c in cmds if isinstance(c, FollowPath)]
    assert len(follow) == 1 and core.stats.redundancy_truncations == 1
    np.testing.assert_array_equal(follow[0].viewpoint_keys, keys[:4])
    assert follow[0].from_index == 2  # the index the body reports stays that of the core's path
    np.testing.assert_array_equal(core.path.waypoints_W, wps[:4])


def test_a_traffic_hold_still_needed_after_a_base_link_freeze_is_issued_again():
    """The runtime has one hold: the link-back release ended a traffic hold too, and the core, which still
    believed it was giving way, never re-issued it: the robot drove on towards the teammate."""
    from fleetscan.agent.checks import PeerState
    from fleetscan.agent.events import HoldPosition

    core = RobotCore(AgentConfig(robot_id=2, arch="centralized"), {1: RobotConfig(), 2: RobotConfig()})
    core.position_W = np.array([0.0, 0.0, 2.0])
    core.path = _ActivePath(3, np.array([[0.0, 0.0, 2.0], [10.0, 0.0, 2.0]]), np.array([-1, 7]), np.zeros(2),
                            np.zeros(2))
    core.next_waypoint = 1
    core.peers = {1: PeerState(1, np.array([3.0, 0.0, 2.0]), 0.0, 0.5, 1.0, False)}  # right of way, ahead

    def holds(cmds):
        return [c.hold for c in cmds if isinstance(c, HoldPosition)]

    assert holds(core._traffic(0.0)) == [True]
    core._last_base_msg = 0.0
    assert holds(core._check_base_link(core.config.base_timeout_s + 1.0)) == [True]  # link lost: frozen
    assert core._traffic(7.0) == []
    core._last_base_msg = 8.0
    assert holds(core._check_base_link(8.0)) == [False]  # link back: the runtime holds no more
    assert holds(core._traffic(8.0)) == [True]  # the teammate is still ahead: give way again


def _wall_at_x(tmap, x_m, weight=0.5):
    """A surface slab across the grid at ``x_m`` (phi < 0 in one voxel layer)."""
    i = SPEC.world_to_index(np.array([[x_m, 1.0, 1.0]]))[0][0]
    tmap.tsdf[i, :, :] = -0.05
    tmap.weight[i, :, :] = weight


def _check(core, start_W, end_W):
    core.position_W = np.asarray(start_W, float)
    core.path = _ActivePath(3, np.array([start_W, end_W], float), np.array([-1, 7]), np.zeros(2), np.zeros(2))
    return any(isinstance(c, StopMotion) for c in core._path_checks(2.0))


def test_a_path_from_a_spot_too_close_to_surface_is_not_stopped_for_that_surface():
    """The robot stands inside the check's margin of a wall (seen after it stopped there): the way out is
    not blocked by the wall it leaves; a way towards the wall, or along it, still is."""
    core = _core_with_path()
    _wall_at_x(core.patches.fused, 1.6)          # voxel centre x = 1.625: 0.625 m from x = 1.0
    # radius 1 m, margin = 1 - half a voxel diagonal (0.217) = 0.78 m > 0.625 m: the start is inside it
    assert not _check(core, [1.0, 1.0, 1.0], [0.3, 1.0, 1.0]) and core.stats.obstacle_stops == 0
    assert _check(core, [1.0, 1.0, 1.0], [2.5, 1.0, 1.0]) and core.stats.obstacle_stops == 1


def test_surface_near_a_start_outside_the_margin_is_checked_in_full():
    core = _core_with_path()
    _wall_at_x(core.patches.fused, 2.1)          # centre 2.125: 1.125 m from the start, outside the margin
    # the path ends 0.625 m from the wall, inside the margin: the start's footprint is not skipped
    assert _check(core, [1.0, 1.0, 1.0], [1.5, 1.0, 1.0])
