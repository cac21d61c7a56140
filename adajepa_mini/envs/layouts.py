"""PointMaze layouts: the medium maze, a seeded generator of diverse 8x8 mazes, cell geometry and goals.

A layout is a grid of 0 (open) and 1 (wall), rows top to bottom, with a wall border; cells are 1 x 1
and centred as in gymnasium-robotics: cell (row, col) of an H x W layout has its centre at
x = (col + 0.5) - W / 2, y = H / 2 - (row + 0.5).

Diverse mazes (after PLDM / HWM-PLDM, as the paper): :func:`generate_layouts` draws connected 8x8
layouts by walling random interior cells, one at a time, keeping a wall only if the open cells stay
connected, until a drawn number of open cells in :data:`OPEN_CELLS_RANGE` is left (the medium maze has
26 of 36). :func:`diverse_layouts` gives the 30 of :data:`DIVERSE_SEED`: 25 for training, 5 held out.

Tasks (start and goal states, zero velocity): :func:`medium_tasks` as the paper's PointMaze-Medium
(two distinct open cells at Euclidean cell distance > 3, jitter +-0.25) and :func:`layout_tasks` as its
held-out layouts (start uniform over open cells, goal at BFS shortest-path distance 3-5, jitter +-0.1).
"""
from __future__ import annotations

import heapq
import math
from collections import deque
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..validation import check_number

MEDIUM_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1),
    (1, 0, 0, 1, 1, 0, 0, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, 1, 0, 0, 0, 1, 1, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, 0, 1, 0, 0, 1, 0, 1),
    (1, 0, 0, 0, 1, 0, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1),
)
"""gymnasium-robotics' ``MEDIUM_MAZE`` (26 open cells)"""
MAZES = {"medium": MEDIUM_MAZE}
"""named layouts accepted as ``maze=``"""
LAYOUT_SIZE_RANGE = (3, 32)
"""closed range of a layout's rows and columns"""

DIVERSE_SIZE = 8
DIVERSE_SEED = 0
N_TRAIN_LAYOUTS, N_HELDOUT_LAYOUTS = 25, 5
OPEN_CELLS_RANGE = (18, 27)
"""closed range of open cells (of the 36 interior ones) in a generated 8x8 layout: 50-75% open"""

MEDIUM_MIN_DISTANCE = 3.0     # Euclidean cell distance between start and goal must exceed it
MEDIUM_JITTER = 0.25
LAYOUT_PATH_RANGE = (3, 5)    # BFS shortest-path distance in cells, closed
LAYOUT_JITTER = 0.1
EPISODES_PER_HELDOUT_LAYOUT = 10

Layout = tuple[tuple[int, ...], ...]


def check_layout(layout: object, option: str = "maze") -> Layout:
    """``layout`` as a tuple of tuples of 0/1 if it is a rectangular grid of 0 (open) / 1 (wall) with
    rows and columns in :data:`LAYOUT_SIZE_RANGE`, a wall border and an open cell; else a ValueError."""
    what = f"{option} must be 'medium' or a layout (a list of equal-length rows of 0 = open / 1 = wall)"
    try:
        grid = np.array(layout)
    except (TypeError, ValueError):
        raise ValueError(f"{what}, got {layout!r}") from None
    if grid.ndim != 2 or grid.dtype.kind not in "biuf" or grid.size == 0:
        raise ValueError(f"{what}, got {layout!r}")
    if not np.isin(grid, (0, 1)).all():
        raise ValueError(f"{what}; it holds values other than 0 and 1: {sorted(set(grid.ravel().tolist()) - {0, 1})}")
    lo, hi = LAYOUT_SIZE_RANGE
    if not (lo <= grid.shape[0] <= hi and lo <= grid.shape[1] <= hi):
        raise ValueError(f"{option}: a layout needs {lo} to {hi} rows and columns, got {grid.shape[0]} x {grid.shape[1]}")
    border = np.concatenate([grid[0], grid[-1], grid[:, 0], grid[:, -1]])
    if not (border == 1).all():
        raise ValueError(f"{option}: a layout needs a wall border (1 all around) so the ball stays inside")
    if not (grid == 0).any():
        raise ValueError(f"{option}: a layout needs at least one open cell (0)")
    return tuple(tuple(int(v) for v in row) for row in grid)


def get_layout(maze: object) -> Layout:
    """A maze name from :data:`MAZES` or an explicit layout, checked (:func:`check_layout`)."""
    if isinstance(maze, str):
        if maze not in MAZES:
            raise ValueError(f"unknown maze {maze!r}; valid: {', '.join(map(repr, MAZES))} or a layout "
                             "(a list of equal-length rows of 0 = open / 1 = wall)")
        return MAZES[maze]
    return check_layout(maze)


# ----------------------------------------------------------------------------- geometry
def open_cells(layout: Layout) -> list[tuple[int, int]]:
    """The (row, col) of every open cell, row-major."""
    return [(r, c) for r, row in enumerate(layout) for c, v in enumerate(row) if v == 0]


def cell_to_xy(layout: Layout, row: float, col: float) -> np.ndarray:
    """World (x, y) of a cell's centre (fractional cells allowed)."""
    h, w = len(layout), len(layout[0])
    return np.array([(col + 0.5) - w / 2, h / 2 - (row + 0.5)])


def xy_to_cell(layout: Layout, x: float, y: float) -> tuple[int, int]:
    """The (row, col) of the cell holding world point (x, y) (possibly outside the layout)."""
    h, w = len(layout), len(layout[0])
    return int(np.floor(h / 2 - y)), int(np.floor(x + w / 2))


def bfs_distances(layout: Layout, start: tuple[int, int]) -> dict[tuple[int, int], int]:
    """Shortest-path distance in cells (4-connected moves through open cells) from ``start`` to every
    reachable open cell."""
    dist = {start: 0}
    queue = deque([start])
    while queue:
        r, c = queue.popleft()
        for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            if layout[nr][nc] == 0 and (nr, nc) not in dist:
                dist[(nr, nc)] = dist[(r, c)] + 1
                queue.append((nr, nc))
    return dist


class PathDistance:
    """Shortest path length through the open cells from any world point to one goal point.

    Nodes are the centres of a ``per_cell`` x ``per_cell`` grid in every open cell (4 per cell: 0.125 from a
    cell's edge, more than the ball's radius 0.1). Moves go to the 8 neighbours, a diagonal only when both
    cells it passes beside are open (no cutting a wall's corner). The nodes of the goal's cell start at their
    straight-line distance to the goal; Dijkstra gives the rest. A point's distance is the best over the 2 x 2
    open nodes around it of (straight line to the node + the node's distance), or the straight line when the
    point shares the goal's cell, so it is exact up to the grid's resolution (a few hundredths of a cell).
    """

    def __init__(self, layout: Layout, goal_xy: np.ndarray, per_cell: int = 4):
        h, w = len(layout), len(layout[0])
        self.layout, self.k, self.goal = layout, per_cell, np.asarray(goal_xy, dtype=float)[:2]
        rows, cols = h * per_cell, w * per_cell
        free = np.kron(np.asarray(layout) == 0, np.ones((per_cell, per_cell), dtype=bool))
        self.free = free
        self.goal_cell = xy_to_cell(layout, *self.goal)
        dist = np.full((rows, cols), np.inf)
        heap: list[tuple[float, int, int]] = []
        gr, gc = self.goal_cell
        for i in range(gr * per_cell, (gr + 1) * per_cell):
            for j in range(gc * per_cell, (gc + 1) * per_cell):
                dist[i, j] = float(np.linalg.norm(self.node_xy(i, j) - self.goal))
                heap.append((dist[i, j], i, j))
        heapq.heapify(heap)
        step = 1.0 / per_cell
        while heap:
            d, i, j = heapq.heappop(heap)
            if d > dist[i, j]:
                continue
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    ni, nj = i + di, j + dj
                    if (di == dj == 0) or not (0 <= ni < rows and 0 <= nj < cols) or not free[ni, nj]:
                        continue
                    if di and dj and not (free[i + di, j] and free[i, j + dj]):
                        continue
                    nd = d + step * (math.sqrt(2.0) if di and dj else 1.0)
                    if nd < dist[ni, nj]:
                        dist[ni, nj] = nd
                        heapq.heappush(heap, (nd, ni, nj))
        self.node_distance = dist

    def node_xy(self, i: float, j: float) -> np.ndarray:
        """World (x, y) of node (i, j) (fractional indices allowed)."""
        return cell_to_xy(self.layout, (i + 0.5) / self.k - 0.5, (j + 0.5) / self.k - 0.5)

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """Path length from each (..., 2) point (extra trailing fields are ignored) to the goal."""
        xy = np.asarray(xy, dtype=float)[..., :2]
        h, w = len(self.layout), len(self.layout[0])
        fi = (h / 2 - xy[..., 1]) * self.k - 0.5       # fractional node indices
        fj = (xy[..., 0] + w / 2) * self.k - 0.5
        i0, j0 = np.floor(fi).astype(int), np.floor(fj).astype(int)
        best = np.full(xy.shape[:-1], np.inf)
        rows, cols = self.node_distance.shape
        for di in (0, 1):
            for dj in (0, 1):
                i, j = np.clip(i0 + di, 0, rows - 1), np.clip(j0 + dj, 0, cols - 1)
                node = np.stack([(j + 0.5) / self.k - w / 2, h / 2 - (i + 0.5) / self.k], axis=-1)
                best = np.minimum(best, np.linalg.norm(xy - node, axis=-1) + self.node_distance[i, j])
        cr = np.floor(h / 2 - xy[..., 1]).astype(int)
        cc = np.floor(xy[..., 0] + w / 2).astype(int)
        same = (cr == self.goal_cell[0]) & (cc == self.goal_cell[1])
        return np.where(same, np.linalg.norm(xy - self.goal, axis=-1), best)


def is_connected(layout: Layout) -> bool:
    """Whether every open cell can be reached from every other."""
    cells = open_cells(layout)
    return bool(cells) and len(bfs_distances(layout, cells[0])) == len(cells)


# ---------------------------------------------------------------------------- generation
def random_layout(rng: np.random.Generator, size: int = DIVERSE_SIZE,
                  open_cells_range: tuple[int, int] = OPEN_CELLS_RANGE) -> Layout:
    """A connected ``size`` x ``size`` layout with a wall border and a drawn number of open cells."""
    interior = [(r, c) for r in range(1, size - 1) for c in range(1, size - 1)]
    lo, hi = open_cells_range
    if not 1 <= lo <= hi <= len(interior):
        raise ValueError(f"open_cells_range must satisfy 1 <= lo <= hi <= {len(interior)}, got {open_cells_range}")
    while True:
        target = int(rng.integers(lo, hi + 1))
        grid = [[1] * size] + [[1] + [0] * (size - 2) + [1] for _ in range(size - 2)] + [[1] * size]
        n_open = len(interior)
        for i in rng.permutation(len(interior)):
            if n_open == target:
                break
            r, c = interior[i]
            grid[r][c] = 1
            if is_connected(grid):
                n_open -= 1
            else:
                grid[r][c] = 0
        if n_open == target:
            return tuple(tuple(row) for row in grid)


def generate_layouts(n: int, seed: int, size: int = DIVERSE_SIZE) -> list[Layout]:
    """``n`` distinct connected layouts (none equal to the medium maze), deterministic in ``seed``."""
    n = check_number("n", n, 1, 10_000, integer=True)
    rng = np.random.default_rng(seed)
    out: list[Layout] = []
    while len(out) < n:
        layout = random_layout(rng, size)
        if layout not in out and layout != MEDIUM_MAZE:
            out.append(layout)
    return out


@lru_cache(maxsize=1)
def diverse_layouts() -> tuple[tuple[Layout, ...], tuple[Layout, ...]]:
    """(25 training layouts, 5 held-out layouts): the first 25 and last 5 of ``generate_layouts(30,
    DIVERSE_SEED)``."""
    layouts = generate_layouts(N_TRAIN_LAYOUTS + N_HELDOUT_LAYOUTS, DIVERSE_SEED)
    return tuple(layouts[:N_TRAIN_LAYOUTS]), tuple(layouts[N_TRAIN_LAYOUTS:])


# --------------------------------------------------------------------------------- tasks
@dataclass(frozen=True)
class MazeTask:
    """One navigation episode: start and goal cells and their jittered 4-D states (x, y, vx = vy = 0)."""

    layout: Layout
    start_cell: tuple[int, int]
    goal_cell: tuple[int, int]
    start_state: np.ndarray
    goal_state: np.ndarray


def _task(layout: Layout, start: tuple[int, int], goal: tuple[int, int], jitter: float,
          rng: np.random.Generator) -> MazeTask:
    def state(cell):
        return np.array([*(cell_to_xy(layout, *cell) + rng.uniform(-jitter, jitter, 2)), 0.0, 0.0])
    return MazeTask(layout, start, goal, state(start), state(goal))


def medium_tasks(n: int, rng: np.random.Generator, layout: Layout = MEDIUM_MAZE) -> list[MazeTask]:
    """``n`` tasks as the paper's PointMaze-Medium: two distinct open cells drawn without replacement,
    redrawn until their Euclidean distance in cells exceeds 3; positions jittered by +-0.25."""
    cells = open_cells(layout)
    tasks = []
    while len(tasks) < n:
        i, j = rng.choice(len(cells), 2, replace=False)
        if np.hypot(cells[i][0] - cells[j][0], cells[i][1] - cells[j][1]) > MEDIUM_MIN_DISTANCE:
            tasks.append(_task(layout, cells[i], cells[j], MEDIUM_JITTER, rng))
    return tasks


def layout_tasks(layout: Layout, n: int, rng: np.random.Generator,
                 path_range: tuple[int, int] = LAYOUT_PATH_RANGE) -> list[MazeTask]:
    """``n`` tasks as the paper's held-out layouts: a start cell uniform over open cells and a goal cell
    uniform over those at BFS distance in ``path_range`` (a start without one is redrawn); jitter +-0.1."""
    cells = open_cells(layout)
    lo, hi = path_range
    if not any(lo <= d <= hi for s in cells for d in bfs_distances(layout, s).values()):
        raise ValueError(f"layout has no two open cells at shortest-path distance {lo}-{hi}")
    tasks = []
    while len(tasks) < n:
        start = cells[rng.integers(len(cells))]
        far = [c for c, d in sorted(bfs_distances(layout, start).items()) if lo <= d <= hi]
        if far:
            tasks.append(_task(layout, start, far[rng.integers(len(far))], LAYOUT_JITTER, rng))
    return tasks


EVAL_MAZES = ("medium", "heldout")
"""the goal sets of a PointMaze evaluation: medium-maze tasks, or the held-out layouts' BFS tasks"""


def evaluation_tasks(maze: str, n: int, seed: int) -> list[tuple[str, MazeTask]]:
    """``n`` (label, task) pairs of an evaluation seed, fixed by it: ``medium`` draws :func:`medium_tasks`
    (label ``medium``); ``heldout`` draws ``ceil(n / 5)`` :func:`layout_tasks` per held-out layout in
    turn from one generator (so n = 50 gives :func:`heldout_tasks`' tasks) and interleaves them, so any
    n is balanced over the layouts (labels ``heldout0`` .. ``heldout4``)."""
    if maze not in EVAL_MAZES:
        raise ValueError(f"maze: unknown maze {maze!r}; valid mazes: {', '.join(EVAL_MAZES)}")
    rng = np.random.default_rng(seed)
    if maze == "medium":
        return [("medium", t) for t in medium_tasks(n, rng)]
    per = -(-n // N_HELDOUT_LAYOUTS)
    lists = [layout_tasks(layout, per, rng) for layout in diverse_layouts()[1]]
    return [(f"heldout{k}", lists[k][i]) for i in range(per) for k in range(N_HELDOUT_LAYOUTS)][:n]


def heldout_tasks(seed: int = 0) -> list[MazeTask]:
    """The paper's unseen-layout evaluation: 10 tasks on each of the 5 held-out layouts (50 in all)."""
    rng = np.random.default_rng(seed)
    return [t for layout in diverse_layouts()[1] for t in layout_tasks(layout, EPISODES_PER_HELDOUT_LAYOUT, rng)]
