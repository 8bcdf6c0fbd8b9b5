"""Guide: a coarse navigation function over the known static obstacles, for the
leader's escape from a local minimum of the potential field.

Why this (and not only another vortex sense or a wall follow): the worlds of
formation.worlds trap the field in pockets of several discs and in front of walls with
one gap, where switching the vortex sense loops between two minima and a wall follow
can circle a pocket.  A grid search over the obstacles the robots know (the scenario's
static discs) answers "which way round" for every place at once, at start-up, so no
control tick pays for it and the leader takes it up from wherever the field left it;
the moving obstacles stay the field's.

The grid (GRID m cells over the start, the goal and MARGIN around them) blocks every
cell closer than ``narrow`` to a disc surface (the clearance of a formation contracted
to a column) and makes cells closer than ``wide`` (the full formation's clearance) cost
more, so the way down keeps the formation's width where the world has room and narrows
only through a gap.  Dijkstra from the goal gives every cell its cost-to-go; the
carrot is LOOK_AHEAD metres down its steepest descent.
"""
from __future__ import annotations

import heapq
import math

import numpy as np

GRID = 0.25            # m, cell size
MARGIN = 12.0          # m of world searched beyond the start and the goal
WIDE_COST = 4.0        # extra cost per metre travelled per metre of missing width
MAX_CELLS = 120_000    # a bigger world gets a coarser grid


def clearance_field(xs: np.ndarray, ys: np.ndarray, discs) -> np.ndarray:
    """(ny, nx) distance from each cell centre to the nearest disc surface (inf if none)."""
    X, Y = np.meshgrid(xs, ys)
    out = np.full(X.shape, np.inf)
    for cx, cy, r in discs:
        np.minimum(out, np.hypot(X - cx, Y - cy) - r, out=out)
    return out


class NavigationField:
    """Cost-to-go to the goal over the grid (Dijkstra from the goal), computed once: from
    any cell the steepest descent leads to the goal, so the leader can take it up from
    wherever the potential field left it (no re-planning in a control tick)."""

    def __init__(self, start, goal, discs, narrow: float, wide: float):
        discs = [tuple(map(float, d)) for d in discs]
        start, goal = np.asarray(start[:2], float), np.asarray(goal[:2], float)
        lo = np.minimum(start, goal) - MARGIN
        hi = np.maximum(start, goal) + MARGIN
        h = GRID
        while ((hi - lo) / h).prod() > MAX_CELLS:
            h *= 1.5
        self.h, self.lo = h, lo
        self.nx, self.ny = nx, ny = int((hi[0] - lo[0]) / h) + 1, int((hi[1] - lo[1]) / h) + 1
        xs, ys = lo[0] + h * np.arange(nx), lo[1] + h * np.arange(ny)
        near = [d for d in discs if lo[0] - d[2] - wide < d[0] < hi[0] + d[2] + wide
                and lo[1] - d[2] - wide < d[1] < hi[1] + d[2] + wide]
        clear = clearance_field(xs, ys, near)
        free = (clear >= narrow).reshape(-1)
        weight = (1.0 + np.clip(wide - clear, 0.0, None) * WIDE_COST).reshape(-1)
        g = self.index(*goal)
        free[g] = True
        self.free = free
        self.cost = self._dijkstra(g, free.tolist(), weight.tolist())
        self.goal = (float(goal[0]), float(goal[1]))
        self.discs, self.wide = near, wide
        self.reachable = math.isfinite(self.value(*start))

    def index(self, x: float, y: float) -> int:
        j = min(self.nx - 1, max(0, int(round((x - self.lo[0]) / self.h))))
        i = min(self.ny - 1, max(0, int(round((y - self.lo[1]) / self.h))))
        return i * self.nx + j

    def xy(self, k: int) -> tuple[float, float]:
        i, j = divmod(k, self.nx)
        return float(self.lo[0] + j * self.h), float(self.lo[1] + i * self.h)

    def _dijkstra(self, g: int, free: list, weight: list) -> list:
        nx, ny, h = self.nx, self.ny, self.h
        d = h * math.sqrt(2)
        moves = [(-nx - 1, -1, -1, d), (-nx, -1, 0, h), (-nx + 1, -1, 1, d), (-1, 0, -1, h),
                 (1, 0, 1, h), (nx - 1, 1, -1, d), (nx, 1, 0, h), (nx + 1, 1, 1, d)]
        cost = [math.inf] * (nx * ny)
        cost[g] = 0.0
        heap = [(0.0, g)]
        pop, push = heapq.heappop, heapq.heappush
        while heap:
            c, k = pop(heap)
            if c > cost[k]:
                continue
            i, j = divmod(k, nx)
            wk = weight[k]
            for dk, di, dj, step in moves:
                a, b = i + di, j + dj
                if 0 <= a < ny and 0 <= b < nx:
                    m = k + dk
                    if free[m]:
                        nc = c + step * 0.5 * (wk + weight[m])
                        if nc < cost[m]:
                            cost[m] = nc
                            push(heap, (nc, m))
        self._moves = moves
        return cost

    def open_to_goal(self, x: float, y: float, keep: float | None = None) -> bool:
        """The straight way from (x, y) to the goal keeps ``keep`` (default ``wide``:
        the whole formation can take it) from every disc surface."""
        keep = self.wide if keep is None else keep
        gx, gy = self.goal
        dx, dy = gx - x, gy - y
        L2 = dx * dx + dy * dy
        for cx, cy, r in self.discs:
            u = 0.0 if L2 < 1e-12 else min(1.0, max(0.0, ((cx - x) * dx + (cy - y) * dy) / L2))
            if math.hypot(x + u * dx - cx, y + u * dy - cy) - r < keep:
                return False
        return True

    def value(self, x: float, y: float) -> float:
        """Cost-to-go from the cell of (x, y) (from the nearest reachable cell within
        1 m, if that cell is blocked); inf where the goal cannot be reached."""
        k = self._cell(x, y)
        return math.inf if k is None else self.cost[k]

    def _cell(self, x: float, y: float) -> int | None:
        k = self.index(x, y)
        if math.isfinite(self.cost[k]):
            return k
        best, bc = None, math.inf
        r = int(1.0 / self.h) + 1
        i0, j0 = divmod(k, self.nx)
        for i in range(max(0, i0 - r), min(self.ny, i0 + r + 1)):
            for j in range(max(0, j0 - r), min(self.nx, j0 + r + 1)):
                c = self.cost[i * self.nx + j] + self.h * math.hypot(i - i0, j - j0) * 4.0
                if c < bc:
                    best, bc = i * self.nx + j, c
        return best if math.isfinite(bc) else None

    def carrot(self, x: float, y: float, ahead: float) -> tuple[float, float]:
        """The point ``ahead`` metres down the steepest descent from (x, y)."""
        k = self._cell(x, y)
        if k is None:
            return self.goal
        cost, nx, ny = self.cost, self.nx, self.ny
        steps = int(ahead / self.h + 0.5)
        for _ in range(steps):
            if cost[k] == 0.0:
                return self.goal
            i, j = divmod(k, nx)
            best, bc = k, cost[k]
            for dk, di, dj, _s in self._moves:
                a, b = i + di, j + dj
                if 0 <= a < ny and 0 <= b < nx and cost[k + dk] < bc:
                    best, bc = k + dk, cost[k + dk]
            if best == k:
                break
            k = best
        return self.xy(k)
