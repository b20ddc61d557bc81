"""The paper's 6x6 risky maze (its motivating example and Maze experiment), tabular.

The layout (MAZE_LAYOUT) is our reconstruction, drawn in docs/environments.md. Observation:
the cell index ``row * 6 + col`` (row 0 at the top). Actions in the paper's order: 0 up,
1 down, 2 left, 3 right; a move into a wall or off the grid stays put and costs the step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import gymnasium
from gymnasium import spaces
import numpy as np

from sim_bridge.envs.common import (
    check_discrete_action, check_finite, check_horizon, check_nonnegative, InvalidParameterError,
    ResetNeededError)

MAZE_LAYOUT: tuple[str, ...] = (
    '......',
    '.####G',
    '.####.',
    '.####R',
    '.####.',
    'S.....',
)
"""The reconstructed maze, one string per row, top row first."""

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
ACTION_NAMES = ('up', 'down', 'left', 'right')
# (row, col) displacement of each action; row 0 is the top, so "up" decreases the row.
_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1))

SHORT_PATH: tuple[int, ...] = (RIGHT,) * 5 + (UP,) * 4
"""Start -> right along the bottom -> up the right column through R -> G (9 moves)."""

LONG_PATH: tuple[int, ...] = (UP,) * 5 + (RIGHT,) * 5 + (DOWN,)
"""Start -> up the left column -> along the top -> down into G (11 moves)."""


@dataclass(frozen=True)
class MazeGrid:
    """A parsed maze layout: its size and the cells of start, goal, red and walls."""

    rows: int
    cols: int
    start: int
    goal: int
    red: frozenset[int]
    walls: frozenset[int]

    @classmethod
    def parse(cls, layout: Sequence[str]) -> MazeGrid:
        """Parse a layout of equal-length strings over the characters ``.#SGR``."""
        rows = len(layout)
        cols = len(layout[0]) if rows else 0
        if rows == 0 or cols == 0 or any(len(line) != cols for line in layout):
            raise InvalidParameterError('layout must be non-empty rows of equal length')
        cells: dict[str, list[int]] = {char: [] for char in '.#SGR'}
        for r, line in enumerate(layout):
            for c, char in enumerate(line):
                if char not in cells:
                    raise InvalidParameterError(
                        f'layout has an unknown character {char!r} at row {r}, column {c}')
                cells[char].append(r * cols + c)
        if len(cells['S']) != 1 or len(cells['G']) != 1:
            raise InvalidParameterError('layout must have exactly one S and one G')
        return cls(rows, cols, cells['S'][0], cells['G'][0],
                   frozenset(cells['R']), frozenset(cells['#']))

    @property
    def num_cells(self) -> int:
        """Return the number of cells (walls included)."""
        return self.rows * self.cols

    def move(self, cell: int, action: int) -> int:
        """Return the cell reached from ``cell`` by ``action`` (walls and edges block)."""
        row, col = divmod(cell, self.cols)
        d_row, d_col = _MOVES[action]
        new_row, new_col = row + d_row, col + d_col
        if not (0 <= new_row < self.rows and 0 <= new_col < self.cols):
            return cell
        target = new_row * self.cols + new_col
        return cell if target in self.walls else target


class RiskyMazeEnv(gymnasium.Env[np.int64, np.int64]):
    """The 6x6 maze: -1 per step, -1 + 30*N(0,1) on entering red, +10 on reaching the goal.

    Reward of a step, decided by the cell it ends in: the goal pays ``goal_reward``
    (instead of the step cost, so the 11-move long path returns 10 * -1 + 10 = 0 and the
    9-move short path 8 * -1 + 10 + noise = 2 + noise); a red cell pays
    ``step_reward + red_noise_scale * N(0,1)`` every time a step ends there (also when a
    blocked move keeps the agent on it); any other cell pays ``step_reward``.
    The episode terminates at the goal and is truncated after ``horizon`` steps.
    """

    metadata = {'render_modes': ['ansi', 'rgb_array'], 'render_fps': 4}
    # rgb_array colours per layout character (and the agent), 32 pixels a cell.
    COLOURS = {'.': (235, 235, 235), '#': (40, 40, 40), 'S': (180, 180, 200),
               'G': (60, 170, 80), 'R': (210, 50, 50), 'A': (40, 90, 220)}
    CELL_PX = 32

    def __init__(self, step_reward: float = -1.0, goal_reward: float = 10.0,
                 red_noise_scale: float = 30.0, horizon: int = 100,
                 risk_averse_max_moves: int = 14, layout: Sequence[str] = MAZE_LAYOUT,
                 render_mode: str | None = None) -> None:
        """Build the maze; every risk parameter defaults to the paper's value."""
        self.grid = MazeGrid.parse(layout)
        self.step_reward = check_finite('step_reward', step_reward)
        self.goal_reward = check_finite('goal_reward', goal_reward)
        self.red_noise_scale = check_nonnegative('red_noise_scale', red_noise_scale)
        self.horizon = check_horizon(horizon)
        self.risk_averse_max_moves = check_horizon(risk_averse_max_moves)
        if render_mode is not None and render_mode not in self.metadata['render_modes']:
            raise InvalidParameterError(f'render_mode must be None, "ansi" or "rgb_array", got '
                                        f'{render_mode!r}')
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(self.grid.num_cells)
        self.action_space = spaces.Discrete(4)
        self._cell = self.grid.start
        self._moves = 0
        self._first_action: int | None = None
        self._red_visits = 0
        self._done = True
        self._started = False

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.int64, dict[str, Any]]:
        """Put the agent on the start cell; ``seed`` seeds the red-cell noise."""
        super().reset(seed=seed)
        self._cell = self.grid.start
        self._moves = 0
        self._first_action = None
        self._red_visits = 0
        self._done = False
        self._started = True
        return np.int64(self._cell), self._info()

    def step(self, action: Any) -> tuple[np.int64, float, bool, bool, dict[str, Any]]:
        """Move one cell (or stay, if blocked) and pay the reward of the cell reached."""
        if self._done:
            raise ResetNeededError(
                'RiskyMaze: call reset() before step()' if not self._started
                else 'RiskyMaze: the episode has ended; call reset() before step()')
        move = check_discrete_action(self.action_space, action)
        if self._first_action is None:
            self._first_action = move
        self._cell = self.grid.move(self._cell, move)
        self._moves += 1
        terminated = self._cell == self.grid.goal
        noise = 0.0
        if terminated:
            reward = self.goal_reward
        else:
            reward = self.step_reward
            if self._cell in self.grid.red:
                self._red_visits += 1
                noise = float(self.red_noise_scale * self.np_random.standard_normal())
                reward += noise
        truncated = not terminated and self._moves >= self.horizon
        self._done = terminated or truncated
        info = self._info()
        info['reward_noise'] = noise
        if self._done:
            info['risk_averse'] = bool(
                self._first_action == UP and terminated
                and self._moves <= self.risk_averse_max_moves)
        return np.int64(self._cell), float(reward), terminated, truncated, info

    def render(self) -> str | np.ndarray | None:
        """Draw the maze with the agent: text ("ansi", agent ``A``) or an RGB image."""
        if self.render_mode not in ('ansi', 'rgb_array'):
            return None
        chars = [list(line) for line in self._layout_rows()]
        row, col = divmod(self._cell, self.grid.cols)
        chars[row][col] = 'A'
        if self.render_mode == 'ansi':
            return '\n'.join(' '.join(line) for line in chars) + '\n'
        px = self.CELL_PX
        image = np.zeros((self.grid.rows * px, self.grid.cols * px, 3), dtype=np.uint8)
        for r, line in enumerate(chars):
            for c, char in enumerate(line):
                image[r * px:(r + 1) * px, c * px:(c + 1) * px] = self.COLOURS[char]
                image[r * px, c * px:(c + 1) * px] = 255        # grid lines
                image[r * px:(r + 1) * px, c * px] = 255
        return image

    def _layout_rows(self) -> list[str]:
        """Rebuild the layout text from the parsed grid."""
        rows = []
        for r in range(self.grid.rows):
            line = ''
            for c in range(self.grid.cols):
                cell = r * self.grid.cols + c
                line += ('S' if cell == self.grid.start else 'G' if cell == self.grid.goal
                         else 'R' if cell in self.grid.red else '#' if cell in self.grid.walls
                         else '.')
            rows.append(line)
        return rows

    def _info(self) -> dict[str, Any]:
        """Describe the current position and the episode so far."""
        row, col = divmod(self._cell, self.grid.cols)
        return {
            'cell': self._cell, 'row': row, 'col': col, 'moves': self._moves,
            'reached_goal': self._cell == self.grid.goal, 'red_visits': self._red_visits,
            'first_action': self._first_action,
        }


def expected_rewards(env: RiskyMazeEnv | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return the deterministic transition table and the expected reward of every (s, a).

    Returns ``(next_cell, reward)``, both of shape (num_cells, 4). The red cell's noise has
    mean zero, so its expected reward is the plain step reward.
    """
    env = env if env is not None else RiskyMazeEnv()
    grid = env.grid
    next_cell = np.zeros((grid.num_cells, 4), dtype=np.int64)
    reward = np.zeros((grid.num_cells, 4), dtype=np.float64)
    for cell in range(grid.num_cells):
        for action in range(4):
            target = grid.move(cell, action)
            next_cell[cell, action] = target
            reward[cell, action] = env.goal_reward if target == grid.goal else env.step_reward
    return next_cell, reward


def optimal_q_values(gamma: float = 0.999, env: RiskyMazeEnv | None = None,
                     max_iterations: int = 100_000) -> np.ndarray:
    """Return the optimal Q-values (num_cells, 4) by value iteration on expected rewards.

    The goal is absorbing with value 0 and the time limit is ignored (infinite-horizon
    discounted problem). Wall cells and the goal are never acted in: their rows are 0.
    The iteration stops when the values no longer change at all; with deterministic moves
    this happens once every cell's best route to the goal has been found.
    """
    if not 0.0 <= gamma < 1.0:
        raise InvalidParameterError(f'gamma must be in [0, 1), got {gamma!r}')
    env = env if env is not None else RiskyMazeEnv()
    grid = env.grid
    next_cell, reward = expected_rewards(env)
    acting = np.ones(grid.num_cells, dtype=bool)
    acting[list(grid.walls)] = False
    acting[grid.goal] = False
    value = np.zeros(grid.num_cells)
    q = np.zeros((grid.num_cells, 4))
    for _ in range(max_iterations):
        q = np.where(acting[:, None], reward + gamma * value[next_cell], 0.0)
        new_value = np.where(acting, q.max(axis=1), 0.0)
        if np.array_equal(new_value, value):
            break
        value = new_value
    return q


def softmax_policy(q: np.ndarray, temperature: float) -> np.ndarray:
    """Return softmax(q / temperature) along the last axis."""
    if not temperature > 0.0:
        raise InvalidParameterError(f'temperature must be > 0, got {temperature!r}')
    logits = np.asarray(q, dtype=np.float64) / temperature
    logits = logits - logits.max(axis=-1, keepdims=True)
    weights = np.exp(logits)
    return weights / weights.sum(axis=-1, keepdims=True)


def risk_neutral_policy(temperature: float, gamma: float = 0.999) -> np.ndarray:
    """Return the paper's pre-computed risk-neutral maze policy, shape (36, 4).

    It is the softmax of the optimal Q-values (value iteration on expected rewards) at the
    given temperature; rows of walls and of the goal are uniform.
    """
    return softmax_policy(optimal_q_values(gamma), temperature)
