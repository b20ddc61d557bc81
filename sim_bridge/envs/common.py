"""Shared pieces of the risk-modified environments: errors, checks, region noise, slot backends."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
import functools
import math
import threading
from typing import Any, Callable, Iterator, NamedTuple, Protocol, Sequence
import warnings

import gymnasium
from gymnasium import spaces
import numpy as np

NOISE_MODES = ('entry', 'per_step')
"""Allowed values of ``noise_mode``: once per episode on entering the region, or every step."""


class EnvironmentInputError(ValueError):
    """Base class of every bad-input error raised by the sim_bridge environments."""


class UnknownEnvironmentError(EnvironmentInputError):
    """An environment id that is not registered with gymnasium."""


class InvalidActionError(EnvironmentInputError):
    """An action of the wrong type, dtype or shape, non-finite, or outside the action space."""


class InvalidParameterError(EnvironmentInputError):
    """A constructor argument (risk parameter, horizon, mode) with an impossible value."""


class ResetNeededError(gymnasium.error.ResetNeeded, RuntimeError):
    """A step before the first reset or after the episode ended."""


class MujocoCompileWarning(UserWarning):
    """A MuJoCo model-compiler warning other than the known, harmless deprecation notice."""


def check_noise_mode(noise_mode: str) -> str:
    """Return ``noise_mode`` if it is one of NOISE_MODES, else raise InvalidParameterError."""
    if noise_mode not in NOISE_MODES:
        raise InvalidParameterError(
            f'noise_mode must be one of {NOISE_MODES}, got {noise_mode!r}')
    return noise_mode


def check_horizon(horizon: int) -> int:
    """Return ``horizon`` as an int if it is a positive integer, else raise."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise InvalidParameterError(f'horizon must be a positive integer, got {horizon!r}')
    return int(horizon)


def check_nonnegative(name: str, value: float) -> float:
    """Return ``value`` as a float if it is finite and >= 0, else raise."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(f'{name} must be a number, got {value!r}') from None
    if not np.isfinite(number) or number < 0.0:
        raise InvalidParameterError(f'{name} must be finite and >= 0, got {value!r}')
    return number


def check_finite(name: str, value: float) -> float:
    """Return ``value`` as a float if it is finite, else raise."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise InvalidParameterError(f'{name} must be a number, got {value!r}') from None
    if not np.isfinite(number):
        raise InvalidParameterError(f'{name} must be finite, got {value!r}')
    return number


def check_discrete_action(space: spaces.Discrete, action: Any) -> int:
    """Return ``action`` as an int if it is an integer scalar inside ``space``, else raise."""
    if isinstance(action, np.ndarray):
        if action.shape != ():
            raise InvalidActionError(
                f'action must be an integer scalar, got an array of shape {action.shape}')
        action = action[()]
    # bool is an int subclass in Python; a True/False action is almost surely a bug.
    if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
        raise InvalidActionError(
            f'action must be an integer scalar, got {type(action).__name__} {action!r}')
    value = int(action)
    if not space.start <= value < space.start + space.n:
        raise InvalidActionError(
            f'action {value} is outside the action space {space} '
            f'(valid: {space.start}..{space.start + space.n - 1})')
    return value


class BoxActionChecker:
    """Validate actions for one Box space quickly (bounds kept as Python floats).

    MuJoCo actions have 1 to 8 entries, where a Python loop over floats is several
    times faster than numpy reductions; the check runs on every step.
    """

    def __init__(self, space: spaces.Box) -> None:
        """Precompute the bounds of ``space``."""
        self.space = space
        self.shape = space.shape
        self.low = [float(v) for v in space.low.reshape(-1)]
        self.high = [float(v) for v in space.high.reshape(-1)]

    def __call__(self, action: Any) -> np.ndarray:
        """Return ``action`` as an array if it lies inside the space, else raise."""
        array = action if isinstance(action, np.ndarray) else np.asarray(action)
        if array.dtype.kind != 'f':
            raise InvalidActionError(
                f'action must have a floating dtype, got {array.dtype} '
                f'({type(action).__name__})')
        if array.shape != self.shape:
            raise InvalidActionError(
                f'action must have shape {self.shape}, got {array.shape}')
        # NaN fails both comparisons, so this also rejects non-finite values (and no
        # clipping: an out-of-range action is a caller bug and is reported, not hidden).
        for value, low, high in zip(array.reshape(-1).tolist(), self.low, self.high):
            if not (low <= value <= high and math.isfinite(value)):
                self._raise(array)
        return array

    def _raise(self, array: np.ndarray) -> None:
        """Raise the InvalidActionError that names the offending entries."""
        flat = array.reshape(-1)
        bad = [i for i, v in enumerate(flat.tolist())
               if not (self.low[i] <= v <= self.high[i] and math.isfinite(v))]
        raise InvalidActionError(
            f'action {array.tolist()} is non-finite or outside the action space bounds '
            f'[{self.space.low.tolist()}, {self.space.high.tolist()}] at index {bad}')


def action_checker(space: spaces.Space) -> Callable[[Any], Any]:
    """Return a function that validates one action for ``space`` and normalises it."""
    if isinstance(space, spaces.Discrete):
        return functools.partial(check_discrete_action, space)
    if isinstance(space, spaces.Box):
        return BoxActionChecker(space)
    raise TypeError(f'unsupported action space {space}')


def derive_seed(rng: np.random.Generator) -> int:
    """Draw a seed for an inner simulator from the environment's own generator."""
    return int(rng.integers(0, 2**63 - 1))


def _generator_state(env: gymnasium.Env) -> dict[str, Any] | None:
    """Return the bit-generator state of an env's np_random (None before its first seed)."""
    rng = env.unwrapped._np_random
    return None if rng is None else rng.bit_generator.state


def generator_from_state(state: dict[str, Any] | None) -> np.random.Generator | None:
    """Return a generator in a saved bit-generator state (None for None: never seeded)."""
    if state is None:
        return None
    rng = np.random.Generator(getattr(np.random, state['bit_generator'])())
    rng.bit_generator.state = state
    return rng


def _set_generator_state(env: gymnasium.Env, state: dict[str, Any] | None) -> None:
    env.unwrapped._np_random = generator_from_state(state)


def rng_state(env: gymnasium.Env) -> dict[str, Any]:
    """Return what an env's next resets draw from: its generators and whether it started.

    Between episodes that is all the state our envs carry (a reset rebuilds the rest), so
    restoring it makes the following episodes repeat exactly. Inner gymnasium envs held as
    attributes (the MuJoCo and Box2D simulators) are included.
    """
    base = env.unwrapped
    inner = {name: _generator_state(value) for name, value in sorted(vars(base).items())
             if isinstance(value, gymnasium.Env)}
    return {'np_random': _generator_state(base), 'inner': inner,
            'started': getattr(base, '_started', None)}


def set_rng_state(env: gymnasium.Env, state: dict[str, Any]) -> None:
    """Put an env back into a state from rng_state() (between episodes)."""
    base = env.unwrapped
    inner = {name: value for name, value in vars(base).items()
             if isinstance(value, gymnasium.Env)}
    if sorted(inner) != sorted(state['inner']):
        raise InvalidParameterError(f'{type(base).__name__}: saved inner envs '
                                    f'{sorted(state["inner"])}, this env has {sorted(inner)}')
    _set_generator_state(base, state['np_random'])
    for name, value in inner.items():
        _set_generator_state(value, state['inner'][name])
    if state['started'] is not None:
        base._started = bool(state['started'])


class SlotSteps(NamedTuple):
    """One step of a slot backend: a row per slot; rows of slots not stepped hold zeros."""

    obs: np.ndarray
    """(B, *obs_shape): each stepped slot's next observation."""
    reward: np.ndarray
    """(B,) float64."""
    terminated: np.ndarray
    """(B,) bool."""
    truncated: np.ndarray
    """(B,) bool."""
    infos: list[dict[str, Any]]
    """B step infos, {} for the slots not stepped."""


class SlotBackend(Protocol):
    """What sim_bridge.vector.VectorEnv steps its B slots through.

    Per-slot gym envs, shards of them, gymnasium's vector envs, or one batched object of a
    domain (BATCHED_ENTRY_POINTS: DrivingSlots, the MuJoCo slots) that gives the same
    results as the per-slot envs. ``step`` steps exactly the slots in ``active`` (all
    inside an episode; the actions already validated); rng_states() uses rng_state()'s
    layout, so a snapshot of one backend restores into any other.
    """

    observation_space: spaces.Space
    action_space: spaces.Space
    dt: float
    """Control period in seconds (MuJoCo: frame_skip * timestep); 0 where the env has none."""

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[Any, dict[str, Any]]]:
        """Start episodes in ``slots`` (seeded where a seed is given); return (obs, info)."""

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step the slots in ``active`` with their rows of ``actions``."""

    def rng_states(self) -> list[dict[str, Any]]:
        """Return each slot's rng_state() (between episodes)."""

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put each slot's generators back (restore)."""

    def close(self) -> None:
        """Release the slots' simulators and processes."""


@dataclass
class RegionNoise:
    """Zero-mean Gaussian reward noise paid inside a region of the state space.

    In ``"entry"`` mode the noise is drawn once per episode, on the first step that ends
    inside the region; in ``"per_step"`` mode on every step that ends inside it.
    """

    scale: float
    mode: str = 'entry'
    entered: bool = False
    steps_inside: int = 0

    def __post_init__(self) -> None:
        """Validate the scale and the mode."""
        self.scale = check_nonnegative('noise_scale', self.scale)
        self.mode = check_noise_mode(self.mode)

    def reset(self) -> None:
        """Forget the region visits of the previous episode."""
        self.entered = False
        self.steps_inside = 0

    def sample(self, inside: bool, rng: np.random.Generator) -> float:
        """Return the noise for a step that ends inside (or outside) the region."""
        if not inside:
            return 0.0
        first = not self.entered
        self.entered = True
        self.steps_inside += 1
        if self.mode == 'per_step' or first:
            return float(self.scale * rng.standard_normal())
        return 0.0


_MUJOCO_WARNING_LOCK = threading.Lock()
# The one compiler notice gymnasium's own XML files trigger with mujoco 4 (half_cheetah.xml).
_KNOWN_COMPILE_NOTICES = ("compiler attribute 'settotalmass' is deprecated",)


@contextlib.contextmanager
def quiet_mujoco_compile() -> Iterator[None]:
    """Route MuJoCo warnings to Python while a model compiles.

    MuJoCo's default handler prints to stderr and appends MUJOCO_LOG.TXT in the working
    directory. Inside this block a user handler receives them instead: the known
    'settotalmass is deprecated' notice is dropped, anything else becomes a
    MujocoCompileWarning, and the previous handler is restored afterwards.
    """
    import mujoco

    caught: list[str] = []
    with _MUJOCO_WARNING_LOCK:
        previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(caught.append)
        try:
            yield
        finally:
            mujoco.set_mju_user_warning(previous)
    for message in caught:
        if not any(notice in message for notice in _KNOWN_COMPILE_NOTICES):
            warnings.warn(message, MujocoCompileWarning, stacklevel=3)
