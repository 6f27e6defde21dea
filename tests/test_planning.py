import math

import cv2
import numpy as np
import pytest
from goalvlm.actions import Action
from goalvlm.config import GoalVLMConfig
from goalvlm.planning import (
    Controller,
    ControlState,
    IncrementalDilation,
    Planner,
    descend,
    dilate_mask,
    disk_kernel,
    geodesic_distance,
    traversable_map,
)
from hypothesis import given, settings
from hypothesis import strategies as st

CFG = GoalVLMConfig()
RES = CFG.mapping.resolution_m


def l_corridor(size: int = 200, width: int = 20) -> np.ndarray:
    free = np.zeros((size, size), bool)
    free[20 : 20 + width, 20:180] = True  # horizontal arm
    free[20:180, 160:180] = True  # vertical arm
    return free


def test_fmm_l_corridor_matches_analytic_geodesic():
    free = l_corridor()
    goal = np.zeros_like(free)
    goal[170, 170] = True
    dist = geodesic_distance(free, goal)
    start = (30, 30)
    corner = (39, 160)  # the inner corner cell the shortest path wraps around
    analytic = math.dist(start, corner) + math.dist(corner, (170, 170))
    assert dist[start] == pytest.approx(analytic, rel=0.03)
    # not the straight line, not a 4-connected Manhattan path
    assert abs(dist[start] - math.dist(start, (170, 170))) > 0.2 * analytic
    assert abs(dist[start] - 280.0) > 0.03 * analytic


def test_planner_l_corridor_distance_and_path():
    free = l_corridor()
    planner = Planner(CFG, free.shape, windowed=False)
    res = planner.plan(~free, free & False, (30, 30), (170, 170))
    assert res.reachable
    goal = np.zeros_like(free)
    goal[170, 170] = True
    trav = planner.traversable(~free, None)
    assert res.distance_m == pytest.approx(geodesic_distance(trav, goal)[30, 30] * RES)
    # the agent radius keeps the path 4 cells off the inner corner: a little longer than a point's path
    point = (math.dist((30, 30), (39, 160)) + math.dist((39, 160), (170, 170))) * RES
    assert point < res.distance_m < 1.05 * point
    assert res.path[0] == (30, 30) and len(res.path) > 10


def test_unreachable_goal_is_inf_not_zero():
    trav = np.ones((50, 50), bool)
    trav[:, 25] = False
    goal = np.zeros_like(trav)
    goal[5, 40] = True
    dist = geodesic_distance(trav, goal)
    assert np.isinf(dist[5, 5]) and np.isinf(dist[:, :25]).all()
    assert dist[5, 40] == 0.0 and np.isfinite(dist[:, 26:]).all()
    assert np.isinf(dist[:, 25]).all()  # walls are unreachable too

    obstacle = ~trav
    planner = Planner(CFG, trav.shape)
    res = planner.plan(obstacle, None, (5, 5), (5, 40))
    assert not res.reachable
    assert math.isinf(res.distance_m)
    assert res.short_term_goal == (5, 5)
    ctrl = Controller(CFG, trav.shape)
    assert ctrl.act((5.5, 5.5), 0.0, res.short_term_goal, at_goal=False) != Action.STOP


def test_goal_inside_obstacle_is_unreachable_and_empty_goal_raises():
    trav = np.ones((20, 20), bool)
    trav[10, 10] = False
    goal = np.zeros_like(trav)
    goal[10, 10] = True
    assert np.isinf(geodesic_distance(trav, goal)).all()
    with pytest.raises(ValueError):
        Planner(CFG, (20, 20)).plan(np.zeros((20, 20), bool), None, (1, 1), np.zeros((20, 20), bool))
    with pytest.raises(ValueError):
        Planner(CFG, (20, 20)).plan(np.zeros((20, 20), bool), None, (1, 1), (25, 3))


def test_traversable_map_dilates_and_frees_visited():
    obstacle = np.zeros((40, 40), bool)
    obstacle[20, 20] = True
    visited = np.zeros_like(obstacle)
    visited[20, 17] = True
    trav = traversable_map(obstacle, visited, 0.17, 0.05)  # 3.4 cells -> a 4-cell disk
    assert not trav[20, 24] and trav[20, 25]
    assert not trav[16, 20] and trav[15, 20]
    assert not trav[20, 18]
    assert trav[20, 17]  # visited forced free
    assert trav[0, 0]  # unknown or free space is traversable
    collision = np.zeros_like(obstacle)
    collision[5, 5] = True
    with_bumps = traversable_map(obstacle, None, 0.17, 0.05, collision)
    assert not with_bumps[5, 8] and with_bumps[5, 10]


def random_world(rng: np.random.Generator, size: int = 120) -> np.ndarray:
    obstacle = np.zeros((size, size), bool)
    for _ in range(12):
        r, c = rng.integers(0, size, 2)
        if rng.random() < 0.5:
            obstacle[r, max(c - 30, 0) : c + 30] = True
        else:
            obstacle[max(r - 30, 0) : r + 30, c] = True
    return obstacle


def test_short_term_goal_never_in_obstacle():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(25):
        obstacle = random_world(rng)
        planner = Planner(CFG, obstacle.shape)
        trav = planner.traversable(obstacle, None)
        free_cells = np.argwhere(trav)
        for _ in range(4):
            agent = tuple(free_cells[rng.integers(len(free_cells))])
            goal = tuple(free_cells[rng.integers(len(free_cells))])
            res = planner.plan(obstacle, None, agent, goal)
            if not res.reachable:
                continue
            checked += 1
            stg = res.short_term_goal
            assert trav[stg] and not obstacle[stg]
            assert all(trav[p] for p in res.path)
            path_len = sum(math.dist(a, b) for a, b in zip(res.path, res.path[1:], strict=False))
            assert path_len <= CFG.planning.short_term_goal_cells + 1e-6
            if res.distance_m / RES > CFG.planning.short_term_goal_cells + 2:
                assert stg != agent  # progress whenever the goal is farther than one clip
    assert checked > 50


def test_descend_reaches_goal_and_is_monotone():
    dist = geodesic_distance(np.ones((30, 30), bool), np.pad(np.ones((1, 1), bool), ((15, 14), (15, 14))))
    path = descend(dist, (2, 3), max_cells=100)
    assert path[-1] == (15, 15)
    values = [dist[p] for p in path]
    assert all(b < a for a, b in zip(values, values[1:], strict=False))


def test_windowed_matches_full_and_falls_back_when_window_blocks():
    obstacle = np.zeros((300, 300), bool)
    planner_w = Planner(CFG, obstacle.shape)
    planner_f = Planner(CFG, obstacle.shape, windowed=False)
    a = planner_w.plan(obstacle, None, (100, 100), (120, 150))
    b = planner_f.plan(obstacle, None, (100, 100), (120, 150))
    assert a.windowed and not b.windowed
    assert a.distance_m == pytest.approx(b.distance_m, rel=1e-6)
    assert a.short_term_goal == b.short_term_goal

    # a wall between agent and goal whose ends lie beyond the window margin: the window alone cannot
    # reach the goal, the full-map fallback can
    obstacle[110, 20:280] = True
    planner_w.reset()
    a = planner_w.plan(obstacle, None, (100, 150), (120, 150))
    b = planner_f.plan(obstacle, None, (100, 150), (120, 150))
    assert a.reachable and not a.windowed
    assert a.distance_m == pytest.approx(b.distance_m, rel=1e-6)
    assert a.distance_m > 2 * 130 * RES
    # the next step (the map changed a little) marches once, in a window that holds the whole route
    obstacle[5, 5] = True
    calls = planner_w.fmm_calls
    a = planner_w.plan(obstacle, None, a.path[3], (120, 150))
    b = planner_f.plan(obstacle, None, a.path[0], (120, 150))
    assert a.windowed and not a.reused and planner_w.fmm_calls == calls + 1
    assert a.distance_m == pytest.approx(b.distance_m, rel=0.01)


def test_field_reused_until_something_relevant_changes():
    obstacle = np.zeros((300, 300), bool)
    planner = Planner(CFG, obstacle.shape)
    first = planner.plan(obstacle, None, (50, 50), (120, 130))
    calls = planner.fmm_calls
    again = planner.plan(obstacle, None, (52, 53), (120, 130))
    assert again.reused and planner.fmm_calls == calls
    assert again.distance_m < first.distance_m
    far = obstacle.copy()
    far[290, 5] = True  # outside the window: still reused
    assert planner.plan(far, None, (52, 53), (120, 130)).reused
    near = obstacle.copy()
    near[90, 90] = True  # inside the window: replanned
    res = planner.plan(near, None, (52, 53), (120, 130))
    assert not res.reused and planner.fmm_calls == calls + 1
    res = planner.plan(near, None, (52, 53), (121, 130))  # the goal moved
    assert not res.reused


# --- a grid world with a point robot driven by the controller -------------------------------------


class GridRobot:
    """Continuous pose in cell units on a wall grid; a FORWARD into a wall does not move at all."""

    def __init__(self, walls: np.ndarray, pose: tuple[float, float, float], radius_cells: float = 3.0):
        self.walls = walls
        self.pose = pose
        r = int(math.ceil(radius_cells))
        dr, dc = np.mgrid[-r : r + 1, -r : r + 1]
        keep = dr**2 + dc**2 <= radius_cells**2
        self.offsets = np.stack([dr[keep], dc[keep]], axis=1)
        self.collisions = 0

    def hits(self, row: float, col: float) -> bool:
        cells = self.offsets + (int(math.floor(row)), int(math.floor(col)))
        h, w = self.walls.shape
        if (cells < 0).any() or (cells[:, 0] >= h).any() or (cells[:, 1] >= w).any():
            return True
        return bool(self.walls[cells[:, 0], cells[:, 1]].any())

    def step(self, action: Action) -> None:
        r, c, th = self.pose
        if action == Action.FORWARD:
            step = CFG.planning.forward_step_m / RES
            for t in np.linspace(0.2, 1.0, 5):
                if self.hits(r + t * step * math.sin(th), c + t * step * math.cos(th)):
                    self.collisions += 1
                    return
            self.pose = (r + step * math.sin(th), c + step * math.cos(th), th)
        elif action.is_turn:
            big = action in (Action.TURN_LEFT, Action.TURN_RIGHT)
            deg = CFG.planning.turn_deg if big else CFG.planning.small_turn_deg
            self.pose = (r, c, th + action.turn_sign() * math.radians(deg))


def drive(
    walls: np.ndarray,
    known_obstacle: np.ndarray,
    start: tuple[float, float, float],
    goal: tuple[int, int],
    max_steps: int,
    goal_radius_m: float = 0.25,
) -> tuple[GridRobot, int, Controller]:
    robot = GridRobot(walls, start)
    planner = Planner(CFG, walls.shape)
    ctrl = Controller(CFG, walls.shape)
    visited = np.zeros(walls.shape, bool)
    for step in range(max_steps):
        r, c, th = robot.pose
        cell = (int(math.floor(r)), int(math.floor(c)))
        visited[cell] = True
        ctrl.update((r, c), th)
        res = planner.plan(known_obstacle, visited, cell, goal, collision=ctrl.collision)
        at_goal = math.dist((r, c), (goal[0] + 0.5, goal[1] + 0.5)) * RES <= goal_radius_m
        action = ctrl.act((r, c), th, res.short_term_goal, at_goal)
        if action == Action.STOP:
            return robot, step, ctrl
        robot.step(action)
    return robot, max_steps, ctrl


def maze() -> np.ndarray:
    walls = np.zeros((120, 120), bool)
    walls[[0, -1], :] = True
    walls[:, [0, -1]] = True
    walls[40, 0:85] = True  # opening on the right
    walls[80, 35:120] = True  # opening on the left
    walls[40:66, 60] = True  # a spur into the middle band
    walls[100:120, 70] = True  # a spur in front of the goal room
    return walls


def test_robot_reaches_goal_through_maze():
    walls = maze()
    start = (15.0, 15.0, math.radians(-90.0))
    goal = (105, 100)
    # the path is ~11 m: ~45 forward steps plus turns
    robot, steps, ctrl = drive(walls, walls, start, goal, max_steps=200)
    assert steps < 200, f"did not arrive, ended at {robot.pose}"
    assert math.dist(robot.pose[:2], goal) * RES <= 0.3
    assert not ctrl.status.gave_up


def test_robot_escapes_dead_end_after_collision():
    walls = np.zeros((100, 140), bool)
    walls[[0, -1], :] = True
    walls[:, [0, -1]] = True
    walls[30:70, 20:120] = True  # a block between a lower and an upper corridor, open at both ends
    glass = walls.copy()
    glass[1:30, 100] = True  # an unmapped pane closing the lower corridor: a dead end the map does not show
    start = (15.0, 30.0, 0.0)
    goal = (15, 125)
    # in and out of the dead end, then ~14 m around the block
    robot, steps, ctrl = drive(glass, walls, start, goal, max_steps=300)
    assert robot.collisions >= 1
    assert ctrl.collision[1:30, 90:100].any()
    assert steps < 300, f"stuck at {robot.pose}"
    assert math.dist(robot.pose[:2], goal) * RES <= 0.3


# --- controller rules -----------------------------------------------------------------------------


def test_bearing_rule_converges_without_oscillation():
    ctrl = Controller(CFG, (100, 100))
    target = (50, 90)  # straight along +x from the agent at (50.5, 50.5)
    for start_deg in range(-180, 180):
        th = math.radians(start_deg)
        signs = []
        for _ in range(12):
            b = ctrl.bearing((50.5, 50.5), th, target)
            action = ctrl._choose((50.5, 50.5), th, target, at_goal=False)
            if action == Action.FORWARD:
                assert abs(b) <= math.radians(CFG.planning.forward_tolerance_deg) + 1e-9
                break
            signs.append(action.turn_sign())
            deg = CFG.planning.turn_deg if action in (Action.TURN_LEFT, Action.TURN_RIGHT) else 10.0
            th += action.turn_sign() * math.radians(deg)
        else:
            pytest.fail(f"no FORWARD from {start_deg} deg")
        assert len(set(signs)) <= 1, f"turn direction flipped from {start_deg} deg: {signs}"
        assert len(signs) <= 9


def test_heading_convention_rows_follow_y():
    ctrl = Controller(CFG, (100, 100))
    # a target at larger row is +y: at theta = +90 deg it is straight ahead
    assert ctrl.bearing((10.5, 10.5), math.radians(90), (30, 10)) == pytest.approx(0.0, abs=1e-9)
    assert ctrl.act((10.5, 10.5), math.radians(90), (30, 10), at_goal=False) == Action.FORWARD
    assert ctrl.act((10.5, 10.5), 0.0, (30, 10), at_goal=False) == Action.TURN_LEFT  # CCW towards +y


def test_stop_rule():
    ctrl = Controller(CFG, (50, 50))
    assert ctrl.act((10.5, 10.5), 0.0, (10, 20), at_goal=True) == Action.STOP
    assert ctrl.act((10.5, 10.5), 0.0, (10, 10), at_goal=False) != Action.STOP


def test_collision_marks_cells_ahead_widens_and_gives_up():
    ctrl = Controller(CFG, (100, 100))
    pose = (50.5, 50.5)
    assert ctrl.act(pose, 0.0, (50, 80), at_goal=False) == Action.FORWARD
    assert ctrl.update(pose, 0.0)  # it did not move
    assert ctrl.status.collided and ctrl.status.stuck_steps == 1
    marked = np.argwhere(ctrl.collision)
    assert (marked[:, 1] > 50).all()  # only ahead (+x)
    assert marked[:, 1].min() >= 50 + 3
    first = int(ctrl.collision.sum())
    ctrl.act(pose, 0.0, (50, 80), at_goal=False)
    ctrl.update(pose, 0.0)
    assert int(ctrl.collision.sum()) > first  # widened
    assert not ctrl.collision[50, 50]
    for _ in range(CFG.planning.max_stuck_steps):
        ctrl.act(pose, 0.0, (50, 80), at_goal=False)
        ctrl.update(pose, 0.0)
    assert ctrl.status.gave_up
    ctrl.reset()
    assert not ctrl.status.gave_up and ctrl.collision.any()
    # a forward that moved clears the stuck count
    ctrl.act(pose, 0.0, (50, 80), at_goal=False)
    ctrl.update((50.5, 55.5), 0.0)
    assert not ctrl.status.collided and ctrl.status.stuck_steps == 0


def test_cycle_guard_key_hashes_and_compares_by_value():
    a, b = ControlState(3, 4, 5), ControlState(3, 4, 5)
    assert a is not b and a == b and hash(a) == hash(b)
    assert len({a, b, ControlState(3, 4, 6)}) == 2
    with pytest.raises(AttributeError):
        a.row = 7  # frozen


def test_cycle_guard_fires_on_a_repeated_state():
    ctrl = Controller(CFG, (100, 100), cycle_repeats=3)
    fired = []
    # a ping-pong: left, right, left, right ... in the same cell
    for i in range(6):
        th = 0.0 if i % 2 == 0 else math.radians(30)
        ctrl.update((20.5, 20.5), th)
        fired.append(ctrl.status.oscillating)
        ctrl.act((20.5, 20.5), th, (20, 60), at_goal=False)
    assert fired.index(True) == 4  # the third visit of (20, 20, heading 0)
    assert ctrl.status.cycles >= 1

    fresh = Controller(CFG, (100, 100))
    for i in range(30):  # straight motion never repeats a state
        fresh.update((20.5, 20.5 + 2 * i), 0.0)
        assert not fresh.status.oscillating


def test_cycle_guard_forces_a_committed_turn_and_bounded_give_up():
    ctrl = Controller(CFG, (100, 100), cycle_repeats=2, max_cycles=2)
    actions = []
    for _ in range(12):
        ctrl.update((20.5, 20.5), 0.0)
        actions.append(ctrl.act((20.5, 20.5), 0.0, (20, 20), at_goal=False))
    assert ctrl.status.gave_up
    assert Action.TURN_LEFT in actions


def test_two_instances_share_no_state():
    a, b = Controller(CFG, (60, 60)), Controller(CFG, (60, 60))
    a.act((30.5, 30.5), 0.0, (30, 50), at_goal=False)
    a.update((30.5, 30.5), 0.0)
    assert a.collision.any() and not b.collision.any()
    assert a.status is not b.status and b.status.stuck_steps == 0
    assert a._history is not b._history and len(b._history) == 0

    p, q = Planner(CFG, (60, 60)), Planner(CFG, (60, 60))
    p.plan(np.zeros((60, 60), bool), None, (5, 5), (50, 50))
    assert p.distance_field() is not None and q.distance_field() is None and q.fmm_calls == 0
    p.planning.agent_radius_m = 0.5
    assert q.planning.agent_radius_m == CFG.planning.agent_radius_m == 0.17
    for cls in (Planner, Controller):
        mutable = {k for k, v in vars(cls).items() if isinstance(v, (list, dict, set, np.ndarray))}
        assert not mutable, f"{cls.__name__} has mutable class attributes {mutable}"


def test_bad_input_is_rejected_clearly():
    planner = Planner(CFG, (20, 20))
    with pytest.raises(ValueError, match="shape"):
        planner.plan(np.zeros((10, 10), bool), None, (1, 1), (2, 2))
    with pytest.raises(ValueError, match="outside"):
        planner.plan(np.zeros((20, 20), bool), None, (-1, 1), (2, 2))
    with pytest.raises(ValueError):
        Planner(CFG, (0, 5))
    with pytest.raises(TypeError, match="bool"):
        planner.plan(np.full((20, 20), 0.2, np.float32), None, (1, 1), (2, 2))
    assert planner.plan(np.zeros((20, 20), np.uint8), None, (1, 1), (2, 2)).reachable


def test_object_goal_in_obstacles_is_reached_with_a_goal_radius():
    obstacle = np.zeros((80, 80), bool)
    obstacle[38:43, 60:66] = True  # a sofa: the object goal's own cells are obstacles
    planner = Planner(CFG, obstacle.shape)
    assert not planner.plan(obstacle, None, (40, 10), obstacle).reachable
    stop_cells = int(CFG.planning.stop_radius_m / RES)
    res = planner.plan(obstacle, None, (40, 10), obstacle, goal_radius_cells=stop_cells)
    assert res.reachable
    # the remaining path ends on the stop radius: about the gap to the sofa minus the radius
    assert res.distance_m == pytest.approx((60 - 10 - stop_cells) * RES, abs=3 * RES)


def test_windowed_plans_are_never_much_worse_than_full_map_plans():
    rng = np.random.default_rng(11)
    compared = 0
    for _ in range(8):
        obstacle = random_world(rng, size=300)
        windowed, full = Planner(CFG, obstacle.shape), Planner(CFG, obstacle.shape, windowed=False)
        free_cells = np.argwhere(full.traversable(obstacle, None))
        for _ in range(5):
            agent = tuple(free_cells[rng.integers(len(free_cells))])
            goal = tuple(free_cells[rng.integers(len(free_cells))])
            a = windowed.plan(obstacle, None, agent, goal)
            b = full.plan(obstacle, None, agent, goal)
            assert a.reachable == b.reachable
            if b.reachable:
                compared += 1
                straight = math.dist(agent, goal) * RES
                # either no worse than the detour bound, or the full map was consulted and gave the same
                assert a.distance_m <= max(b.distance_m * 1.0001, windowed.detour_ratio * straight + 10 * RES)
    assert compared > 20


def test_dilate_mask_equals_a_whole_map_dilation():
    rng = np.random.default_rng(3)
    for trial in range(60):
        shape = (int(rng.integers(1, 40)), int(rng.integers(1, 40)))
        mask = rng.random(shape) < rng.choice([0.0, 0.01, 0.05, 0.5])
        if trial % 7 == 0 and mask.size:
            mask[:] = False
            mask[0, -1] = True  # a lone cell in a corner: the box is clipped at two edges
        kernel = disk_kernel(int(rng.integers(0, 6)))
        expected = cv2.dilate(mask.view(np.uint8), kernel) > 0
        got = dilate_mask(mask, kernel)
        assert got.dtype == bool and np.array_equal(got, expected), (trial, shape)
    with pytest.raises(ValueError, match="bool"):
        dilate_mask(np.zeros((3, 3), np.uint8), disk_kernel(1))


@settings(derandomize=True, max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 59), st.integers(0, 69), st.integers(1, 12),
                          st.integers(1, 12)), min_size=1, max_size=10), st.integers(0, 5))
def test_inflated_obstacles_kept_from_call_to_call_equal_a_fresh_dilation(changes, radius):
    kernel = disk_kernel(radius)
    inflate = IncrementalDilation(kernel)
    blocked = np.zeros((60, 70), bool)
    for add, r, c, h, w in changes:
        blocked[r : r + h, c : c + w] = add  # walls appear, and bump marks are cleared
        assert np.array_equal(inflate(blocked), dilate_mask(blocked, kernel))


def test_a_planner_map_kept_across_steps_is_the_traversable_map_of_each_step():
    planner = Planner(CFG, (60, 60))
    obstacle, visited, collision = np.zeros((60, 60), bool), np.zeros((60, 60), bool), np.zeros((60, 60), bool)
    for step in range(6):
        obstacle[10 + 5 * step, 5:40] = True
        collision[step * 9, 59 - step] = step % 2 == 0
        visited[30, 30 + step] = True
        want = traversable_map(obstacle, visited, CFG.planning.agent_radius_m, CFG.mapping.resolution_m, collision)
        assert np.array_equal(planner.traversable(obstacle, visited, collision), want)
    planner.planning.agent_radius_m = 0.5  # a new radius: a new inflation, not the kept one
    want = traversable_map(obstacle, visited, 0.5, CFG.mapping.resolution_m, collision)
    assert np.array_equal(planner.traversable(obstacle, visited, collision), want)
    with pytest.raises(ValueError, match="inflation kernel"):
        traversable_map(obstacle, visited, 0.5, CFG.mapping.resolution_m, inflate=IncrementalDilation(disk_kernel(1)))
