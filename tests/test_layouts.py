"""PointMaze layouts: the medium maze, the diverse-layout generator, BFS distances and task sampling."""
import numpy as np
import pytest

from adajepa_mini.envs.layouts import (EPISODES_PER_HELDOUT_LAYOUT, LAYOUT_JITTER, LAYOUT_PATH_RANGE, MEDIUM_JITTER,
                                       MEDIUM_MAZE, MEDIUM_MIN_DISTANCE, OPEN_CELLS_RANGE, bfs_distances, cell_to_xy,
                                       PathDistance, check_layout, diverse_layouts, generate_layouts, heldout_tasks, is_connected,
                                       layout_tasks, medium_tasks, open_cells, xy_to_cell)
from adajepa_mini.envs.pointmaze import PointMazeEnv

# a hand-made maze: a corridor around a wall block, with a dead end
#   #######
#   #.....#      (1,1) ... (1,5)
#   #.###.#
#   #.#...#      (3,3) is a dead end reached only from (3,4)
#   #######
HAND = ((1,) * 7, (1, 0, 0, 0, 0, 0, 1), (1, 0, 1, 1, 1, 0, 1), (1, 0, 1, 0, 0, 0, 1), (1,) * 7)


def test_medium_maze_is_the_reference():
    rows = "######## #OO##OO# #OO#OOO# ##OOO### #OO#OOO# #O#OO#O# #OOO#OO# ########".split()
    assert MEDIUM_MAZE == tuple(tuple(int(ch == "#") for ch in row) for row in rows)
    assert len(open_cells(MEDIUM_MAZE)) == 26 and is_connected(MEDIUM_MAZE)


def test_cell_coordinates_follow_gymnasium_robotics():
    np.testing.assert_array_equal(cell_to_xy(MEDIUM_MAZE, 0, 0), [-3.5, 3.5])
    np.testing.assert_array_equal(cell_to_xy(MEDIUM_MAZE, 6, 1), [-2.5, -2.5])
    np.testing.assert_array_equal(cell_to_xy(HAND, 3, 3), [0.0, -1.0])     # 5 rows x 7 cols
    for layout in (HAND, MEDIUM_MAZE):
        for r, c in open_cells(layout):
            assert xy_to_cell(layout, *(cell_to_xy(layout, r, c) + [0.49, -0.49])) == (r, c)
            assert xy_to_cell(layout, *(cell_to_xy(layout, r, c) + [-0.49, 0.49])) == (r, c)


def test_bfs_distances_on_a_hand_made_maze():
    d = bfs_distances(HAND, (1, 1))
    assert d == {(1, 1): 0, (1, 2): 1, (1, 3): 2, (1, 4): 3, (1, 5): 4, (2, 1): 1, (3, 1): 2,
                 (2, 5): 5, (3, 5): 6, (3, 4): 7, (3, 3): 8}
    assert bfs_distances(HAND, (3, 3))[(3, 1)] == 10       # all the way round: (3, 1) is 2 cells away in x
    cut = tuple(tuple(1 if (r, c) == (1, 3) else v for c, v in enumerate(row)) for r, row in enumerate(HAND))
    assert not is_connected(cut) and is_connected(HAND)


def test_path_distance_goes_around_the_walls():
    goal = cell_to_xy(HAND, 3, 3)                       # the dead end, 2 cells right of (3, 1) behind a wall
    d = PathDistance(HAND, goal)
    # the shortest polygon from (3, 1)'s centre hugs the wall block's corners (-1.5, .5), (1.5, .5), (1.5, -.5):
    exact = 2 * np.hypot(0.5, 1.5) + 3 + 1
    # nodes keep 0.125 off the walls (the ball's centre keeps its radius 0.1) and 8-connected moves overestimate
    # a straight run by <= 8.2%; the path through the cell centres would be 10, the straight line 2
    assert exact <= d(cell_to_xy(HAND, 3, 1)) <= 1.15 * exact
    assert d(goal) == 0 and d(goal + [0.3, 0.2]) == pytest.approx(np.hypot(0.3, 0.2))  # same cell: straight
    points = np.stack([cell_to_xy(HAND, r, c) for r, c in [(3, 1), (1, 1), (1, 5), (3, 5), (3, 4)]])
    assert np.all(np.diff(d(points)) < 0)               # shrinks along the corridor, batched over points


def test_diverse_layouts_are_30_distinct_connected_bordered_and_deterministic():
    train, held = diverse_layouts()
    assert len(train) == 25 and len(held) == 5
    layouts = train + held
    assert len(set(layouts)) == 30 and MEDIUM_MAZE not in layouts and not set(train) & set(held)
    for layout in layouts:
        g = np.array(layout)
        assert g.shape == (8, 8) and g[0].all() and g[-1].all() and g[:, 0].all() and g[:, -1].all()
        assert is_connected(layout) and check_layout(layout) == layout
        assert OPEN_CELLS_RANGE[0] <= len(open_cells(layout)) <= OPEN_CELLS_RANGE[1]
    assert generate_layouts(30, 0) == list(layouts)                         # the same seed, the same layouts
    assert generate_layouts(5, 1) != list(layouts[:5])
    sizes = [len(open_cells(layout)) for layout in layouts]
    assert len(set(sizes)) >= 4                                              # open fractions vary


def test_medium_tasks_follow_the_paper():
    tasks = medium_tasks(200, np.random.default_rng(0))
    env = PointMazeEnv()
    for t in tasks:
        assert t.start_cell != t.goal_cell
        assert np.hypot(*np.subtract(t.start_cell, t.goal_cell)) > MEDIUM_MIN_DISTANCE
        for cell, state in ((t.start_cell, t.start_state), (t.goal_cell, t.goal_state)):
            assert np.abs(state[:2] - cell_to_xy(MEDIUM_MAZE, *cell)).max() <= MEDIUM_JITTER
            assert np.all(state[2:] == 0)
            env.check_state(state)
    assert len({(t.start_cell, t.goal_cell) for t in tasks}) > 50
    again = medium_tasks(200, np.random.default_rng(0))
    np.testing.assert_array_equal([t.start_state for t in tasks], [t.start_state for t in again])


def test_heldout_tasks_are_ten_per_layout_at_bfs_distance_3_to_5():
    tasks = heldout_tasks()
    held = diverse_layouts()[1]
    assert [t.layout for t in tasks] == [layout for layout in held for _ in range(EPISODES_PER_HELDOUT_LAYOUT)]
    lo, hi = LAYOUT_PATH_RANGE
    for t in tasks:
        assert lo <= bfs_distances(t.layout, t.start_cell)[t.goal_cell] <= hi
        assert np.abs(t.goal_state[:2] - cell_to_xy(t.layout, *t.goal_cell)).max() <= LAYOUT_JITTER
        PointMazeEnv(maze=t.layout).check_state(t.start_state)
    np.testing.assert_array_equal([t.goal_state for t in tasks], [t.goal_state for t in heldout_tasks()])


def test_layout_tasks_refuse_a_layout_without_such_goals():
    tiny = ((1, 1, 1, 1), (1, 0, 0, 1), (1, 1, 1, 1))
    with pytest.raises(ValueError, match="no two open cells at shortest-path distance 3-5"):
        layout_tasks(tiny, 1, np.random.default_rng(0))
    tasks = layout_tasks(HAND, 30, np.random.default_rng(0), path_range=(8, 10))
    pairs = {frozenset((t.start_cell, t.goal_cell)) for t in tasks}
    in_range = {frozenset(p) for p in (((3, 3), (1, 1)), ((3, 3), (2, 1)), ((3, 3), (3, 1)), ((3, 4), (2, 1)),
                                       ((3, 4), (3, 1)), ((3, 5), (3, 1)))}
    assert pairs <= in_range and len(pairs) >= 3
