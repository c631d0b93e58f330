"""Maze grids shared by the maze domains: cell geometry and Q-iteration waypoints."""

from __future__ import annotations

import numpy as np


class MazeGrid:
    """Grid geometry and Q-iteration waypoints of one maze map (walls are 1)."""

    def __init__(self, maze_map: list[list[int]], scaling: float = 1.0):
        self.walls = np.asarray(maze_map) == 1
        self.rows, self.cols = self.walls.shape
        self.scaling = scaling
        self.open_cells = [tuple(c) for c in np.argwhere(~self.walls)]
        self._next: dict[tuple[int, int], dict[tuple[int, int], tuple[int, int]]] = {}

    def cell_to_xy(self, cell) -> np.ndarray:
        i, j = cell
        return np.array([(j + 0.5) * self.scaling - self.cols / 2 * self.scaling,
                         self.rows / 2 * self.scaling - (i + 0.5) * self.scaling])

    def xy_to_cell(self, xy) -> tuple[int, int]:
        i = int(np.floor((self.rows / 2 * self.scaling - xy[1]) / self.scaling))
        j = int(np.floor((xy[0] + self.cols / 2 * self.scaling) / self.scaling))
        return min(max(i, 0), self.rows - 1), min(max(j, 0), self.cols - 1)

    def next_cells(self, goal: tuple[int, int]) -> dict[tuple[int, int], tuple[int, int]]:
        """Greedy policy of Q-iteration (reward -1 per move) towards ``goal``: cell -> next cell."""
        if goal not in self._next:
            value = np.where(self.walls, -np.inf, -1e6)
            value[goal] = 0.0
            moves = ((1, 0), (-1, 0), (0, 1), (0, -1))
            for _ in range(self.rows * self.cols):
                padded = np.pad(value, 1, constant_values=-np.inf)
                q = np.stack([padded[1 + di:1 + di + self.rows, 1 + dj:1 + dj + self.cols] for di, dj in moves]) - 1
                new = np.where(self.walls, -np.inf, q.max(0))
                new[goal] = 0.0
                if np.array_equal(new, value):
                    break
                value = new
            padded = np.pad(value, 1, constant_values=-np.inf)
            q = np.stack([padded[1 + di:1 + di + self.rows, 1 + dj:1 + dj + self.cols] for di, dj in moves])
            best = q.argmax(0)
            self._next[goal] = {c: (c[0] + moves[best[c]][0], c[1] + moves[best[c]][1]) for c in self.open_cells}
        return self._next[goal]

    def goal_rewards(self, positions: np.ndarray, goal_cell: tuple[int, int], radius: float) -> np.ndarray:
        """1 where a position (n, >= 2; x, y first) lies within ``radius`` of the goal cell's center."""
        goal = self.cell_to_xy(goal_cell)
        return (np.linalg.norm(np.asarray(positions)[:, :2] - goal, axis=1) <= radius).astype(np.float32)

    def relabel_minari_rewards(self, observations, rewards: np.ndarray, goal_cell: tuple[int, int],
                               radius: float) -> np.ndarray:
        """Minari's maze data are rewarded for per-episode goals; D4RL's tasks score one fixed goal:
        1 where the position after the step (``achieved_goal``) lies within ``radius`` of it."""
        if not isinstance(observations, dict) or "achieved_goal" not in observations:
            return rewards
        return self.goal_rewards(np.asarray(observations["achieved_goal"])[1:], goal_cell, radius)

    def waypoint(self, xy: np.ndarray, goal_cell: tuple[int, int], goal_xy: np.ndarray) -> np.ndarray:
        cell = self.xy_to_cell(xy)
        if cell == goal_cell or cell not in self.next_cells(goal_cell):
            return goal_xy
        nxt = self.next_cells(goal_cell)[cell]
        return goal_xy if nxt == goal_cell else self.cell_to_xy(nxt)

    def path(self, xy: np.ndarray, goal_cell: tuple[int, int], goal_xy: np.ndarray) -> np.ndarray:
        """The cell centers from ``xy``'s cell to the goal, the last replaced by ``goal_xy``."""
        cell, nxt = self.xy_to_cell(xy), self.next_cells(goal_cell)
        points = [self.cell_to_xy(cell)]
        while cell != goal_cell and cell in nxt:
            cell = nxt[cell]
            points.append(self.cell_to_xy(cell))
        points[-1] = np.asarray(goal_xy, dtype=float)
        return np.stack(points)

    def carrot(self, xy: np.ndarray, goal_cell: tuple[int, int], goal_xy: np.ndarray,
               lookahead: float) -> np.ndarray:
        """Pure pursuit: the point ``lookahead`` further along the path of cell centers than
        ``xy``'s projection on it. Following it keeps a walker on the corridors' center lines
        and moving through cell centers instead of stopping at each one."""
        points = self.path(xy, goal_cell, goal_xy)
        if len(points) == 1:
            return points[0]
        a, b = points[0], points[1]
        t = np.clip(np.dot(xy - a, b - a) / max(np.dot(b - a, b - a), 1e-12), 0.0, 1.0)
        here, left = a + t * (b - a), lookahead
        for target in points[1:]:
            step = np.linalg.norm(target - here)
            if step >= left:
                return here + (target - here) * (left / step)
            here, left = target, left - step
        return points[-1]
