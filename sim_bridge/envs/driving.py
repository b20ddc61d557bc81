# Size: the Driving Game is one simulator (batch, slots, gym env), checked whole against CeSoR.
"""CeSoR's Driving Game (Greenberg et al. 2022): follow a randomly acting leader car.

DrivingBatch steps B games at once with numpy (the 5 sim steps of an env step are computed
together, closed form); DrivingGameEnv is the gymnasium env, a DrivingBatch of one game.
Each episode draws its leader manoeuvres from a context (reset options, DrivingContext),
which CeSoR's cross-entropy sampler controls. Constants, choices and deviations from the
original code are listed in docs/environments.md ("Driving Game").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import math
from typing import Any, Mapping, Sequence

import gymnasium
from gymnasium import spaces
import numpy as np

from sim_bridge.envs.common import (check_discrete_action, generator_from_state,
                                    InvalidParameterError, ResetNeededError, SlotSteps)

SIM_DT = 0.1
"""Seconds per simulation step."""
AGENT_ACTION_FREQ = 5
"""Sim steps per agent decision (one env.step)."""
LEADER_ACTION_FREQ = 15
"""Sim steps per leader manoeuvre."""
REACTION_DELAY = 7
"""Sim steps by which the policy's view of the leader lags."""
CAR_LENGTH = 3.476
LAG = -2.5
MAX_DEVIATION = 10.0
MIN_LEADER_SPEED = 20.0
LEADER_INIT = (0.0, 40.0, 2.0, 0.0, 0.0)
"""Leader (x, vx, y, vy, ay) at reset before vx is redrawn as N(40, 3^2)."""
AGENT_INIT = (-10.0, 2.0, 40.0, 0.0)
"""Agent base state (x, y, v, theta) before the random offset."""
REWARD_CONSTANTS = (5.0, 0.5, 0.05, 0.1, 0.5, 1.0, 0.5)
"""rc0..rc6: collision, forward, backward, speed, jerk, lane, road."""
EPISODE_LEN = 30.0
"""Default episode length T in seconds (60 decisions)."""
OIL_FACTOR = 2.0
OBS_BOUND = 1e6

LEADER_ACTION_NAMES = ('nothing', 'accelerate', 'decelerate', 'hard_brake', 'turn')
LAB_LEADER_PROBS = (0.35, 0.30, 0.248, 0.002, 0.10)
"""CeSoR's DrivingLab probabilities (the default here)."""
SIM_LEADER_PROBS = (0.3, 0.3, 0.3, 0.0, 0.1)
"""The bare simulator's default probabilities (an option)."""
TRAIN_MID_RATIO = 0.3
TEST_MID_RATIO = 0.2
"""CeSoR draws validation and test episodes with mid 0.2, training ones with 0.3."""

ACTION_NAMES = ('brake', 'left', 'keep', 'right', 'gas')
TURN_POWER = 0.03486
_ACCELERATIONS = np.array([-6.0, 0.0, 0.0, 0.0, 4.0])
_STEERING = np.array([0.0, -TURN_POWER, 0.0, TURN_POWER, 0.0])
# Speed floor of the steering scale (40/v)^2: keeps a stopped car finite (see max_steer).
_MIN_STEER_SPEED = 1e-3
_LOG2 = math.log(2.0)
_TURN_JERK = (4.0 / 3.0) * np.array(
    (44.117, 25.21, 9.211, -3.878, -14.05, -21.33, -25.69, -27.14, -25.69, -21.33, -14.05,
     -3.878, 9.211, 25.21, 44.117))
_TERMINATIONS = (None, 'time', 'no_return')


def _leader_controls() -> np.ndarray:
    """Return the (a_x, j_y) controls of each leader manoeuvre, shape (6, 15, 2).

    Rows: nothing, accelerate, decelerate, hard brake, turn toward -y, turn toward +y.
    """
    t = np.arange(LEADER_ACTION_FREQ, dtype=np.float64)
    half = LEADER_ACTION_FREQ / 2.0
    shape = np.where(t < half, t / half, 1.0 - (t - half) / (LEADER_ACTION_FREQ - half))
    controls = np.zeros((6, LEADER_ACTION_FREQ, 2))
    for row, peak in ((1, 1.0), (2, -2.0), (3, -6.0)):
        controls[row, :, 0] = peak * shape
    controls[4, :, 1] = -_TURN_JERK
    controls[5, :, 1] = _TURN_JERK
    return controls


def _leader_response() -> tuple[np.ndarray, np.ndarray]:
    """Return (Phi, G): state after sub-step t of an interval is Phi[t] @ s0 + G[j, t]."""
    dt = SIM_DT
    a = np.array([[1, dt, 0, 0, 0], [0, 1, 0, 0, 0], [0, 0, 1, dt, dt * dt / 2],
                  [0, 0, 0, 1, dt], [0, 0, 0, 0, 1]], dtype=np.float64)
    b = np.array([[dt * dt / 2, 0], [dt, 0], [0, dt ** 3 / 6], [0, dt * dt / 2], [0, dt]])
    controls = _leader_controls()
    phi = np.zeros((LEADER_ACTION_FREQ, 5, 5))
    g = np.zeros((6, LEADER_ACTION_FREQ, 5))
    power, offset = np.eye(5), np.zeros((6, 5))
    for t in range(LEADER_ACTION_FREQ):
        power = a @ power
        offset = offset @ a.T + controls[:, t] @ b.T
        phi[t], g[:, t] = power, offset
    return phi, g


_PHI, _G = _leader_response()
_INTERVAL_END = _G[:, -1]
# Per coordinate (x, vx, y): the map from an interval-start state (5,) to its value after
# each of the 15 sub-steps (5, 15), and each manoeuvre's offsets (6, 15).
_PHI_BY = [np.ascontiguousarray(_PHI[:, c, :].T) for c in range(3)]
_G_BY = [np.ascontiguousarray(_G[:, :, c]) for c in range(3)]


def softplus(z: np.ndarray | float) -> np.ndarray:
    """Return log(1 + exp(z)), computed stably."""
    return np.logaddexp(0.0, z)


def reward_terms(dx: Any, dy: Any, dvx: Any, y: Any, jerk: Any,
                 rc: Sequence[float] = REWARD_CONSTANTS, car_length: float = CAR_LENGTH
                 ) -> np.ndarray:
    """Return the seven per-sim-step costs r0..r6 stacked on a new first axis.

    The sim-step reward is minus their sum; ``jerk`` is |curr_acc - prev_acc|.
    """
    dx, dy, dvx, y, jerk = (np.asarray(v, dtype=np.float64) for v in (dx, dy, dvx, y, jerk))
    r0 = rc[0] * ((np.abs(dx) < car_length) & (np.abs(dy) < car_length / 2))
    r1 = np.where(dx > LAG, softplus(rc[1] * (dx - LAG)) - _LOG2 + 1.0, 0.0)
    r2 = np.where(dx < LAG, softplus(rc[2] * (LAG - dx)) - _LOG2, 0.0)
    r3 = softplus(rc[3] * np.abs(dvx)) - _LOG2
    r4 = rc[4] * jerk
    r5 = softplus(rc[5] * np.abs(dy)) - _LOG2
    r6 = (np.where(y > 2.0, softplus(rc[6] * (y - 2.0)) - _LOG2, 0.0)
          + np.where(y < -2.0, softplus(-rc[6] * (y + 2.0)) - _LOG2, 0.0))
    return np.stack(np.broadcast_arrays(r0, r1, r2, r3, r4, r5, r6))


def sim_step_reward(dx: Any, dy: Any, dvx: Any, y: Any, jerk: Any,
                    rc: Sequence[float] = REWARD_CONSTANTS) -> np.ndarray:
    """Return the reward of one sim step, minus the sum of the seven costs."""
    return -reward_terms(dx, dy, dvx, y, jerk, rc).sum(axis=0)


def curriculum_episode_len(episode: int, n_train: int, len_init: float = 6.0,
                           len_final: float = EPISODE_LEN) -> int:
    """Return CeSoR's training episode length (s): 6 -> 30 over the first half of training."""
    half = 0.5 * n_train
    if half <= 0:
        return int(len_final)
    return int(len_init + (len_final - len_init) * min(episode, half) / half)


def leader_intervals(episode_len: float) -> int:
    """Return the number of leader decisions in an episode of ``episode_len`` seconds."""
    return math.ceil(round(episode_len / SIM_DT) / LEADER_ACTION_FREQ)


@dataclass(frozen=True)
class DrivingContext:
    """What one episode is drawn from: leader probabilities, initial-state law, length."""

    leader_probs: tuple[float, ...] = LAB_LEADER_PROBS
    leader_actions: tuple[int, ...] | None = None
    x0_scale: float = 10.0
    v0_shift: float = 0.0
    mid_ratio: float = TRAIN_MID_RATIO
    episode_len: float = EPISODE_LEN
    p_oil: float = 0.0
    tag: int = 0        # the sampler's label of the episode (CeSoR: 1 = reference); no physics

    @property
    def sim_steps(self) -> int:
        """Return the episode's number of sim steps."""
        return int(round(self.episode_len / SIM_DT))

    @property
    def intervals(self) -> int:
        """Return the episode's number of leader decisions."""
        return leader_intervals(self.episode_len)

    def replace(self, options: Mapping[str, Any] | None) -> DrivingContext:
        """Return this context with the fields in ``options`` validated and replaced."""
        if not options:
            return self
        if not isinstance(options, Mapping):
            raise InvalidParameterError(f'options must be a dict, got {type(options).__name__}')
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(str(k) for k in options if k not in known)
        if unknown:
            raise InvalidParameterError(
                f'unknown driving context key(s) {unknown}; known: {sorted(known)}')
        values = {k: _CHECKS[k](k, v) for k, v in options.items() if v is not None
                  or k == 'leader_actions'}
        context = dataclasses.replace(self, **values)
        if context.leader_actions is not None and \
                len(context.leader_actions) != context.intervals:
            raise InvalidParameterError(
                f"options['leader_actions'] must have ceil(episode_len / 1.5) = "
                f"{context.intervals} entries for episode_len {context.episode_len}, got "
                f"{len(context.leader_actions)}")
        return context


def _number(key: str, value: Any) -> float:
    """Return ``value`` as a finite float, else raise naming the context key."""
    if isinstance(value, (bool, np.bool_)):
        raise InvalidParameterError(f"options['{key}'] must be a number, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(f"options['{key}'] must be a number, got {value!r}") \
            from None
    if not math.isfinite(number):
        raise InvalidParameterError(f"options['{key}'] must be finite, got {value!r}")
    return number


def _check_probs(key: str, value: Any) -> tuple[float, ...]:
    """Validate 5 non-negative leader probabilities summing to 1 within 1e-6."""
    try:
        probs = tuple(_number(key, v) for v in value)
    except TypeError:
        raise InvalidParameterError(f"options['{key}'] must be a sequence of 5 numbers "
                                    f"{LEADER_ACTION_NAMES}, got {value!r}") from None
    if len(probs) != len(LEADER_ACTION_NAMES):
        raise InvalidParameterError(f"options['{key}'] must have 5 entries "
                                    f"{LEADER_ACTION_NAMES}, got {len(probs)}")
    if min(probs) < 0.0:
        raise InvalidParameterError(f"options['{key}'] must be >= 0, got {probs}")
    if abs(sum(probs) - 1.0) > 1e-6:
        raise InvalidParameterError(f"options['{key}'] must sum to 1 (within 1e-6), got "
                                    f"sum {sum(probs)!r}")
    return probs


def _check_actions(key: str, value: Any) -> tuple[int, ...] | None:
    """Validate an explicit leader-action sequence of integers in 0..4."""
    if value is None:
        return None
    try:
        items = list(value)
    except TypeError:
        raise InvalidParameterError(f"options['{key}'] must be a sequence of integers 0..4, "
                                    f"got {value!r}") from None
    for item in items:
        if isinstance(item, (bool, np.bool_)) or not isinstance(item, (int, np.integer)) \
                or not 0 <= item < len(LEADER_ACTION_NAMES):
            raise InvalidParameterError(f"options['{key}'] entries must be integers in 0..4 "
                                        f"{LEADER_ACTION_NAMES}, got {item!r}")
    return tuple(int(item) for item in items)


def _check_tag(key: str, value: Any) -> int:
    """Validate an integer label in [0, 2**31)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) \
            or not 0 <= value < 2 ** 31:
        raise InvalidParameterError(f"options['{key}'] must be an integer in [0, 2**31), "
                                    f"got {value!r}")
    return int(value)


def _check_nonnegative(key: str, value: Any) -> float:
    """Validate a finite number >= 0."""
    number = _number(key, value)
    if number < 0.0:
        raise InvalidParameterError(f"options['{key}'] must be >= 0, got {value!r}")
    return number


def _check_fraction(key: str, value: Any) -> float:
    """Validate a number in [0, 1]."""
    number = _check_nonnegative(key, value)
    if number > 1.0:
        raise InvalidParameterError(f"options['{key}'] must be in [0, 1], got {value!r}")
    return number


def _check_length(key: str, value: Any) -> float:
    """Validate a positive episode length that is a whole number of sim steps."""
    number = _number(key, value)
    steps = round(number / SIM_DT)
    if number <= 0.0 or steps < 1 or abs(steps * SIM_DT - number) > 1e-9:
        raise InvalidParameterError(
            f"options['{key}'] must be a positive multiple of {SIM_DT} s, got {value!r}")
    return number


_CHECKS = {'leader_probs': _check_probs, 'leader_actions': _check_actions,
           'x0_scale': _check_nonnegative, 'v0_shift': _number, 'mid_ratio': _check_fraction,
           'episode_len': _check_length, 'p_oil': _check_fraction, 'tag': _check_tag}


class DrivingBatch:
    """B Driving Games stepped together with numpy; a finished game idles until reset.

    Agent (x, y, v, theta) and the leader trajectory, drawn whole at reset, live in arrays
    of B rows. step() returns the scaled 5-dim policy inputs, the summed rewards and the
    terminated (point of no return) and truncated (time limit) flags.
    """

    def __init__(self, num_games: int, context: DrivingContext | None = None,
                 reward_constants: Sequence[float] = REWARD_CONSTANTS,
                 max_steer: float = 1.0) -> None:
        """Allocate ``num_games`` idle games; ``context`` is the default of every reset."""
        if isinstance(num_games, bool) or not isinstance(num_games, (int, np.integer)) \
                or num_games < 1:
            raise InvalidParameterError(f'num_games must be a positive integer, got '
                                        f'{num_games!r}')
        self.num_games = n = int(num_games)
        self.context = context if context is not None else DrivingContext()
        rc = tuple(_number('reward_constants', v) for v in reward_constants)
        if len(rc) != 7:
            raise InvalidParameterError(f'reward_constants must have 7 entries, got {len(rc)}')
        self.rc = rc
        self.max_steer = _check_nonnegative('max_steer', max_steer)
        self.x, self.y, self.v, self.theta = (np.zeros(n) for _ in range(4))
        self.acc = np.zeros(n)
        """Each game's current commanded longitudinal acceleration (curr_acc)."""
        self.index = np.zeros(n, dtype=np.int64)
        """Sim steps done in each game's episode."""
        self.sim_steps = np.zeros(n, dtype=np.int64)
        self.intervals = np.zeros(n, dtype=np.int64)
        self.done = np.ones(n, dtype=bool)
        self.cause = np.zeros(n, dtype=np.int8)
        """0 running, 1 time limit, 2 point of no return (see termination())."""
        self.collisions = np.zeros(n, dtype=np.int64)
        self.leader_counts = np.zeros((n, 5), dtype=np.int64)
        """Per game, how often each leader action was drawn (before overrides)."""
        self.leader_forced = np.zeros(n, dtype=np.int64)
        self._capacity = 0
        self._allocate(LEADER_ACTION_FREQ * self.context.intervals + 1)
        self._rows = np.arange(n)
        self._k = np.arange(AGENT_ACTION_FREQ)
        self._k1 = self._k + 1
        self._k_dt = SIM_DT * self._k
        self._k1_dt = SIM_DT * self._k1

    def _allocate(self, capacity: int) -> None:
        """Grow the leader arrays to ``capacity`` sim indices per game (kept contiguous)."""
        if capacity <= self._capacity:
            return
        n, slots = self.num_games, capacity // LEADER_ACTION_FREQ + 1
        grown = {'leader_x': np.zeros((n, capacity)), 'leader_vx': np.zeros((n, capacity)),
                 'leader_y': np.zeros((n, capacity)), 'oil': np.zeros((n, slots), dtype=bool),
                 'drawn': np.zeros((n, slots), dtype=np.int64)}
        for name, array in grown.items():
            old = getattr(self, name, None)
            if old is not None:
                array[:, :old.shape[1]] = old
            setattr(self, name, array)
        self._capacity = capacity
        self._base = (np.arange(n) * capacity)[:, None]     # row offsets for flat gathers
        self._has_oil = bool(self.oil.any())

    def reset(self, games: Sequence[int] | np.ndarray,
              rngs: np.random.Generator | Sequence[np.random.Generator],
              contexts: Sequence[DrivingContext | None] | None = None) -> np.ndarray:
        """Start new episodes in ``games``; return their policy inputs, shape (len, 5).

        ``rngs`` is one generator for all or one per game (drawn in the order of
        ``games``); ``contexts`` one per game, None for the batch's default.
        """
        games = np.asarray(games, dtype=np.int64).reshape(-1)
        count = len(games)
        if isinstance(rngs, np.random.Generator):
            rngs = [rngs] * count
        contexts = [self.context] * count if contexts is None else \
            [c if c is not None else self.context for c in contexts]
        if len(rngs) != count or len(contexts) != count:
            raise InvalidParameterError('reset needs one rng and one context per game')
        own = np.array([c.intervals for c in contexts], dtype=np.int64)
        width = int(own.max())
        self._allocate(LEADER_ACTION_FREQ * width + 1)
        # Per game, two normals (leader vx, agent dv) and uniforms [mid, side, x0, leader
        # actions..., oil...]; everything else below is vectorised over the games.
        normals = np.empty((count, 2))
        uniforms = np.ones((count, 3 + 2 * width))
        for m, (rng, ctx) in enumerate(zip(rngs, contexts)):
            normals[m] = rng.standard_normal(2)
            n = ctx.intervals * (2 if ctx.p_oil > 0.0 else 1)
            uniforms[m, :3 + n] = rng.random(3 + n)
        field = {name: np.array([getattr(c, name) for c in contexts])
                 for name in ('x0_scale', 'v0_shift', 'mid_ratio', 'p_oil')}
        cdf = np.cumsum([c.leader_probs for c in contexts], axis=1)
        cdf /= cdf[:, -1:]
        columns = np.arange(width)
        used = columns < own[:, None]
        drawn = (uniforms[:, 3:3 + width, None] >= cdf[:, None, :4]).sum(axis=2)
        for m, ctx in enumerate(contexts):
            if ctx.leader_actions is not None:
                drawn[m, :ctx.intervals] = ctx.leader_actions
        drawn[~used] = 0
        oil_u = np.take_along_axis(uniforms[:, 3:], own[:, None] + columns, axis=1)
        self.oil[games] = False
        self.oil[games, :width] = used & (oil_u < field['p_oil'][:, None])
        self._has_oil = bool(self.oil.any())
        self.drawn[games] = 0
        self.drawn[games, :width] = drawn
        self.intervals[games] = own
        self.leader_counts[games] = ((drawn[:, :, None] == np.arange(5)) & used[:, :, None]
                                     ).sum(axis=1)
        # Agent offset (CeSoR's get_init_state): x behind by 5 l + Exp(scale), speed noise,
        # with probability mid on the lane line heading into a lane, else in a random lane.
        dv = field['v0_shift'] + 3.0 * normals[:, 1]
        mid, side = uniforms[:, 0] < field['mid_ratio'], np.where(uniforms[:, 1] < 0.5, 1., -1.)
        self.x[games] = (AGENT_INIT[0] + 10.0 - 5.0 * CAR_LENGTH
                         + field['x0_scale'] * np.log1p(-uniforms[:, 2]))
        self.y[games] = np.where(mid, 0.0, 2.0 * side)
        self.v[games] = AGENT_INIT[2] + dv
        self.theta[games] = np.where(mid, side * 0.2007 * 40.0 / (40.0 + dv), 0.0)
        start = np.tile(np.array(LEADER_INIT), (count, 1))
        start[:, 1] += 3.0 * normals[:, 0]
        self._leader_trajectories(games, start, drawn, own)
        self.sim_steps[games] = [c.sim_steps for c in contexts]
        self.index[games] = 0
        self.acc[games] = 0.0
        self.done[games] = False
        self.cause[games] = 0
        self.collisions[games] = 0
        return self.features(games)

    def leader_actions(self, game: int) -> tuple[int, ...]:
        """Return the leader actions drawn (or given) for ``game``'s episode, before overrides."""
        return tuple(self.drawn[game, :int(self.intervals[game])].tolist())

    def _leader_trajectories(self, games: np.ndarray, state: np.ndarray, drawn: np.ndarray,
                             own: np.ndarray) -> None:
        """Build the leader trajectories of ``games`` (closed form but for the speed rule)."""
        count, intervals = drawn.shape
        kind = drawn.copy()
        # Forced acceleration: any interval starting below 20 m/s accelerates instead. Until
        # a game first drops below that speed nothing is forced, so most draws need no loop.
        speeds = state[:, 1, None] + np.cumsum(_INTERVAL_END[kind, 1], axis=1)
        slow = (speeds[:, :-1] < MIN_LEADER_SPEED).any(axis=1) | (state[:, 1] < MIN_LEADER_SPEED)
        for m in np.flatnonzero(slow).tolist():
            speed = state[m, 1]
            for k in range(intervals):
                if speed < MIN_LEADER_SPEED:
                    kind[m, k] = 1
                speed += _INTERVAL_END[kind[m, k], 1]
        forced = (kind != drawn) & (np.arange(intervals) < own[:, None])
        self.leader_forced[games] = forced.sum(axis=1)
        turn = kind == 4
        # Turns alternate lanes: the 1st, 3rd, ... move toward -y, the others toward +y.
        kind[turn & (np.cumsum(turn, axis=1) % 2 == 0)] = 5
        # Interval starts (ay is 0 there): x, vx, y, vy advance by the interval's end state.
        end = _INTERVAL_END[kind]                                   # (count, K, 5)
        starts = np.zeros((count, intervals, 5))
        starts[:, :, 1] = state[:, 1, None] + np.cumsum(end[:, :, 1], axis=1) - end[:, :, 1]
        starts[:, :, 3] = state[:, 3, None] + np.cumsum(end[:, :, 3], axis=1) - end[:, :, 3]
        span = LEADER_ACTION_FREQ * SIM_DT
        step_x = span * starts[:, :, 1] + end[:, :, 0]
        step_y = span * starts[:, :, 3] + end[:, :, 2]
        starts[:, :, 0] = state[:, 0, None] + np.cumsum(step_x, axis=1) - step_x
        starts[:, :, 2] = state[:, 2, None] + np.cumsum(step_y, axis=1) - step_y
        flat = starts.reshape(-1, 5)
        width = intervals * LEADER_ACTION_FREQ + 1
        # One contiguous (count, 15 K) block per coordinate: x, vx, y after every sub-step.
        for array, column in ((self.leader_x, 0), (self.leader_vx, 1), (self.leader_y, 2)):
            inner = (flat @ _PHI_BY[column]).reshape(count, intervals, LEADER_ACTION_FREQ)
            inner += _G_BY[column][kind]
            array[games, 0] = state[:, column]
            array[games, 1:width] = inner.reshape(count, -1)

    def features(self, games: np.ndarray | slice = slice(None)) -> np.ndarray:
        """Return the scaled policy inputs [dx/5, dvx/2, a_x/2, dy/2, 10 theta] of ``games``."""
        rows = self._rows[games]
        seen = rows * self._capacity + np.maximum(self.index[rows] - REACTION_DELAY, 0)
        theta = self.theta[rows]
        out = np.empty((len(rows), 5))
        out[:, 0] = (self.x[rows] - self.leader_x.take(seen)) * 0.2
        out[:, 1] = (self.v[rows] * np.cos(theta) - self.leader_vx.take(seen)) * 0.5
        out[:, 2] = self.acc[rows] * 0.5
        out[:, 3] = (self.y[rows] - self.leader_y.take(seen)) * 0.5
        out[:, 4] = 10.0 * theta
        return out

    def _costs(self, dx: np.ndarray, dy: np.ndarray, dvx: np.ndarray, y: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """Return (r0 + r1 + r2 + r3 + r5 + r6, collision), one softplus call for all terms."""
        rc, ahead = self.rc, dx > LAG
        z = np.empty((4,) + dx.shape)
        # r1 and r2 share one softplus (only one is active); r6 is symmetric in |y| - 2.
        np.multiply(np.where(ahead, rc[1], -rc[2]), dx - LAG, out=z[0])
        np.multiply(rc[3], np.abs(dvx), out=z[1])
        np.multiply(rc[5], np.abs(dy), out=z[2])
        np.multiply(rc[6], np.maximum(np.abs(y) - 2.0, 0.0), out=z[3])
        collision = (np.abs(dx) < CAR_LENGTH) & (np.abs(dy) < CAR_LENGTH / 2)
        # Every z is >= 0, so softplus(z) = z + log1p(exp(-z)) is exact and cheaper here.
        soft = np.exp(-z)
        np.log1p(soft, out=soft)
        soft += z
        total = soft.sum(axis=0) - 4.0 * _LOG2 + ahead + rc[0] * collision
        return total, collision

    def step(self, actions: np.ndarray, active: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Hold each game's action for 5 sim steps; return (obs, reward, terminated, truncated).

        Games that are done, or not in ``active``, keep their state and get reward 0.
        Actions are not validated here (integers in 0..4).
        """
        dt = SIM_DT
        act = ~self.done if active is None else (np.asarray(active, dtype=bool) & ~self.done)
        a0 = _ACCELERATIONS[actions]
        a1 = _STEERING[actions]
        if self._has_oil:
            slot = np.minimum(self.index // LEADER_ACTION_FREQ, self.oil.shape[1] - 1)
            a0 = np.where(self.oil[self._rows, slot], a0 / OIL_FACTOR, a0)
        a0c = a0[:, None]
        v_before = self.v[:, None] + self._k_dt * a0c
        v_mid = v_before + 0.5 * dt * a0c
        # Kinematic bicycle, midpoint rule; heading changes only where the car steers.
        if a1.any():
            scale = 1600.0 / np.maximum(v_before * v_before, _MIN_STEER_SPEED ** 2)
            delta = np.clip(a1[:, None] * scale, -self.max_steer, self.max_steer)
            omega = v_mid * (np.tan(delta) / CAR_LENGTH)
            theta = self.theta[:, None] - dt * np.cumsum(omega, axis=1)
            theta_mid = theta + 0.5 * dt * omega
        else:
            theta = theta_mid = np.repeat(self.theta[:, None], AGENT_ACTION_FREQ, axis=1)
        v_mid *= dt
        x = self.x[:, None] + np.cumsum(v_mid * np.cos(theta_mid), axis=1)
        y = self.y[:, None] + np.cumsum(v_mid * np.sin(theta_mid), axis=1)
        v = self.v[:, None] + self._k1_dt * a0c
        index = self.index[:, None] + self._k1
        at = np.minimum(index, self._capacity - 1) + self._base
        dx = x - self.leader_x.take(at)
        dy = y - self.leader_y.take(at)
        dvx = v * np.cos(theta) - self.leader_vx.take(at)
        costs, collision = self._costs(dx, dy, dvx, y)
        jerk = np.abs(a0 - self.acc)
        costs[:, 0] += self.rc[4] * jerk
        ends = (np.abs(y) > MAX_DEVIATION) | (dx > MAX_DEVIATION)
        no_return = ends.any(axis=1)
        ends |= index >= self.sim_steps[:, None]
        finished = ends.any(axis=1)
        if not finished[act].any():                 # the common case: nobody's episode ends
            return self._commit(act, x[:, -1], y[:, -1], v[:, -1], theta[:, -1], a0,
                                index[:, -1], collision.sum(axis=1), -costs.sum(axis=1))
        last = np.where(finished, ends.argmax(axis=1), AGENT_ACTION_FREQ - 1)
        valid = self._k <= last[:, None]
        pick = (self._rows, last)
        lost = act & no_return & ((np.abs(y[pick]) > MAX_DEVIATION) | (dx[pick] > MAX_DEVIATION))
        truncated = act & finished & ~lost
        reward = -np.where(valid, costs, 0.0).sum(axis=1)
        if lost.any():
            reward[lost] += costs[pick][lost] + self._lump_sums(
                np.flatnonzero(lost), last[lost], x[pick][lost], y[pick][lost],
                v[pick][lost], theta[pick][lost], np.where(last == 0, jerk, 0.0)[lost])
        obs, reward, _, _ = self._commit(act, x[pick], y[pick], v[pick], theta[pick], a0,
                                         index[pick], (collision & valid).sum(axis=1), reward)
        self.done |= lost | truncated
        self.cause[truncated] = 1
        self.cause[lost] = 2
        return obs, reward, lost, truncated

    def _commit(self, act: np.ndarray, x: np.ndarray, y: np.ndarray, v: np.ndarray,
                theta: np.ndarray, acc: np.ndarray, index: np.ndarray, collided: np.ndarray,
                reward: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Store the new state of the games in ``act``; return step()'s results so far."""
        if act.all():
            self.x, self.y, self.v, self.theta = x, y, v, theta
            self.acc = acc.astype(np.float64)
            self.index = index
            self.collisions += collided
        else:
            reward[~act] = 0.0
            for array, value in zip((self.x, self.y, self.v, self.theta, self.acc, self.index),
                                    (x, y, v, theta, acc, index)):
                array[act] = value[act]
            self.collisions[act] += collided[act]
        none = np.zeros(self.num_games, dtype=bool)
        return self.features(), reward, none, none.copy()

    def _lump_sums(self, games: np.ndarray, last: np.ndarray, x: np.ndarray, y: np.ndarray,
                   v: np.ndarray, theta: np.ndarray, jerk: np.ndarray) -> np.ndarray:
        """Return each lost game's frozen-agent rewards against the leader's remaining states.

        The sim indices run from the current one (after sub-step ``last``) to the last one.
        """
        first = self.index[games] + last + 1
        columns = np.arange(self._capacity)
        remaining = (columns >= first[:, None]) & (columns < self.sim_steps[games, None])
        dx = x[:, None] - self.leader_x[games]
        dy = y[:, None] - self.leader_y[games]
        dvx = (v * np.cos(theta))[:, None] - self.leader_vx[games]
        costs, _ = self._costs(dx, dy, dvx, np.broadcast_to(y[:, None], dx.shape))
        costs += self.rc[4] * jerk[:, None]
        return -np.where(remaining, costs, 0.0).sum(axis=1)

    def termination(self, game: int) -> str | None:
        """Return why game ``game`` ended: 'time', 'no_return', or None while it runs."""
        return _TERMINATIONS[int(self.cause[game])]

    def distances(self, game: int) -> tuple[float, float]:
        """Return game ``game``'s current (dx, dy) to the leader (not delayed)."""
        i = min(int(self.index[game]), self._capacity - 1)
        return (float(self.x[game] - self.leader_x[game, i]),
                float(self.y[game] - self.leader_y[game, i]))


def game_info(core: DrivingBatch, game: int, context: DrivingContext) -> dict[str, Any]:
    """Return a game's step info: leader counts, its context, collisions, cause, distances.

    The context is reported so that a recorded episode keeps its importance weight's inputs.
    """
    dx, dy = core.distances(game)
    counts = core.leader_counts[game].tolist()
    info: dict[str, Any] = {f'leader_{name}': count
                            for name, count in zip(LEADER_ACTION_NAMES, counts)}
    info.update({f'context_p_{name}': p
                 for name, p in zip(LEADER_ACTION_NAMES, context.leader_probs)})
    info.update(context_tag=context.tag, leader_action_counts=tuple(counts),
                leader_forced=int(core.leader_forced[game]),
                collisions=int(core.collisions[game]), termination=core.termination(game),
                no_return=bool(core.cause[game] == 2), dx=dx, dy=dy,
                time_s=round(int(core.index[game]) * SIM_DT, 6))
    return info


class DrivingSlots:
    """The slots of a VectorEnv of Driving Games as one DrivingBatch (a SlotBackend).

    Each slot keeps its own generator, seeded as DrivingGameEnv.reset seeds its np_random, and
    draws in the same order, so the episodes are those of per-slot envs, stepped at once.
    """

    def __init__(self, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Build the games from DrivingGameEnv's constructor arguments."""
        self.template = DrivingGameEnv(**env_kwargs)
        self.observation_space = self.template.observation_space
        self.action_space = self.template.action_space
        self.dt = self.template.dt
        core = self.template.core
        self.core = DrivingBatch(num_envs, self.template.default_context, core.rc,
                                 core.max_steer)
        self.rngs: list[np.random.Generator | None] = [None] * num_envs
        self.contexts = [self.template.default_context] * num_envs

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[np.ndarray, dict[str, Any]]]:
        """Start episodes in ``slots`` (seeded where a seed is given); return (obs, info)."""
        options = options if options is not None else [None] * len(slots)
        contexts = [self.template.default_context.replace(o) for o in options]
        for i, seed, context in zip(slots, seeds, contexts):
            if seed is not None or self.rngs[i] is None:
                self.rngs[i] = gymnasium.utils.seeding.np_random(seed)[0]
            self.contexts[i] = context
        obs = self.core.reset(list(slots), [self.rngs[i] for i in slots], contexts)
        results = []
        for row, (i, context) in enumerate(zip(slots, contexts)):
            info = game_info(self.core, i, context)
            info['leader_actions'] = self.core.leader_actions(i)
            info['episode_len'] = context.episode_len
            results.append((obs[row], info))
        return results

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step the active slots together."""
        obs, reward, terminated, truncated = self.core.step(
            np.asarray(actions, dtype=np.int64).reshape(-1), active)
        infos: list[dict[str, Any]] = [{} for _ in range(len(active))]
        for i in np.flatnonzero(active).tolist():
            infos[i] = game_info(self.core, i, self.contexts[i])
        return SlotSteps(obs, reward, terminated, truncated, infos)

    def rng_states(self) -> list[dict[str, Any]]:
        """Return each slot's generator state in rng_state()'s layout (for snapshots)."""
        return [{'np_random': None if rng is None else rng.bit_generator.state, 'inner': {},
                 'started': rng is not None} for rng in self.rngs]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put each slot's generator back (restore)."""
        for i, state in enumerate(states):
            self.rngs[i] = generator_from_state(state['np_random'])

    def close(self) -> None:
        """Nothing to release (numpy arrays only)."""


class DrivingGameEnv(gymnasium.Env[np.ndarray, np.int64]):
    """CeSoR's Driving Game: 5 scaled features, 5 actions, 0.5 s per step, T = 30 s.

    reset(options=...) sets the episode's context (leader_probs, leader_actions, x0_scale,
    v0_shift, mid_ratio, episode_len, p_oil); the constructor kwargs are the defaults.
    The time limit truncates; the point of no return terminates with the lump-sum cost.
    """

    metadata = {'render_modes': ['rgb_array'], 'render_fps': 2}

    def __init__(self, leader_probs: Sequence[float] = LAB_LEADER_PROBS,
                 mid_ratio: float = TRAIN_MID_RATIO, x0_scale: float = 10.0,
                 v0_shift: float = 0.0, episode_len: float = EPISODE_LEN, p_oil: float = 0.0,
                 reward_constants: Sequence[float] = REWARD_CONSTANTS, max_steer: float = 1.0,
                 render_mode: str | None = None) -> None:
        """Build the game; every default is CeSoR's training setting."""
        if render_mode is not None and render_mode not in self.metadata['render_modes']:
            raise InvalidParameterError(f'render_mode must be None or "rgb_array", got '
                                        f'{render_mode!r}')
        self.render_mode = render_mode
        context = DrivingContext().replace({
            'leader_probs': leader_probs, 'mid_ratio': mid_ratio, 'x0_scale': x0_scale,
            'v0_shift': v0_shift, 'episode_len': episode_len, 'p_oil': p_oil})
        self.core = DrivingBatch(1, context, reward_constants, max_steer)
        self.default_context = context
        self.context = context
        self.dt = SIM_DT * AGENT_ACTION_FREQ
        # Finite bounds as in CeSoR (+-1e6); the features stay far inside them in 30 s.
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (5,), np.float64)
        self.action_space = spaces.Discrete(5)
        self._games = np.zeros(1, dtype=np.int64)
        self._action = np.zeros(1, dtype=np.int64)
        self._started = False

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode from the default context updated by ``options``."""
        super().reset(seed=seed)
        context = self.default_context.replace(options)
        self.context = context
        obs = self.core.reset(self._games, self.np_random, [context])[0]
        self._started = True
        info = self._info()
        info['leader_actions'] = self.core.leader_actions(0)
        info['episode_len'] = context.episode_len
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Hold ``action`` for 5 sim steps and return the summed reward."""
        if self.core.done[0]:
            raise ResetNeededError(
                'DrivingGame: call reset() before step()' if not self._started
                else 'DrivingGame: the episode has ended; call reset() before step()')
        self._action[0] = check_discrete_action(self.action_space, action)
        obs, reward, terminated, truncated = self.core.step(self._action)
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), self._info()

    def _info(self) -> dict[str, Any]:
        """Describe the episode so far: leader counts, context, collisions, cause, distances."""
        return game_info(self.core, 0, self.context)

    def render(self) -> np.ndarray | None:
        """Draw a top-down frame: road, lanes, leader (red) and agent (blue) as rectangles."""
        if self.render_mode != 'rgb_array':
            return None
        width, height, px = 480, 120, 8.0           # 8 pixels per metre, 60 m x 15 m
        core = self.core
        i = min(int(core.index[0]), core._capacity - 1)
        leader = (float(core.leader_x[0, i]), float(core.leader_y[0, i]))
        agent = (float(core.x[0]), float(core.y[0]))
        centre = 0.5 * (leader[0] + agent[0])
        image = np.full((height, width, 3), (90, 160, 90), dtype=np.uint8)

        def row(y: float) -> int:
            return int(round(height / 2 - y * px))

        def col(x: float) -> int:
            return int(round(width / 2 + (x - centre) * px))

        image[row(4.0):row(-4.0)] = (110, 110, 110)             # road |y| <= 4
        dashes = (np.arange(width) // 12) % 2 == 0
        image[row(0.0) - 1:row(0.0) + 1, dashes] = (255, 255, 255)    # dashed centre line
        for (x, y), colour in ((leader, (220, 40, 40)), (agent, (40, 80, 230))):
            top, bottom = row(y + CAR_LENGTH / 4), row(y - CAR_LENGTH / 4)
            left, right = col(x - CAR_LENGTH / 2), col(x + CAR_LENGTH / 2)
            top, bottom = max(top, 0), min(bottom, height)
            left, right = max(left, 0), min(right, width)
            if top < bottom and left < right:
                image[top:bottom, left:right] = colour
        return image
