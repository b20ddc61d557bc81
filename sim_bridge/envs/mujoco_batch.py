"""The risky MuJoCo envs of all the slots of a VectorEnv in one object (a SlotBackend).

Physics runs per slot in a tight loop over MjData objects sharing one MjModel; the
observations, reward terms, region noise, termination and truncation are numpy over the
batch. Each slot keeps the two generators its gym env would hold (np_random and the inner
v5 env's), seeded and drawn in the same order, so every result equals the gym env's bit for
bit (tests/sim_bridge/test_mujoco_batch.py).
"""

from __future__ import annotations

import itertools
from typing import Any, Sequence

from gymnasium.utils import seeding
import mujoco
import numpy as np

from sim_bridge.envs.common import (derive_seed, generator_from_state, InvalidParameterError,
                                    ResetNeededError, SlotSteps)
from sim_bridge.envs.mujoco_risk import (RiskyAntEnv, RiskyHalfCheetahEnv,
                                         RiskyInvertedPendulumEnv, RiskyMujocoEnv)

Columns = list[tuple[str, list]]
"""Info fields of the stepped slots: (key, one value per slot), in the gym env's key order."""


class RiskyMujocoSlots:
    """B slots of one risky MuJoCo env; a subclass per domain supplies its reward terms.

    Built from the env's own constructor arguments: a template env validates them and
    provides the model, spaces and parameters, so the slots are the env the user asked for.
    """

    env_class: type[RiskyMujocoEnv] = RiskyMujocoEnv
    post_constraint = False
    """Whether a step ends with mj_rnePostConstraint. The v5 env always calls it, but it only
    fills cacc, cfrc_int and cfrc_ext, which mj_step does not read: only the domains whose
    reward or observation use cfrc_ext (Ant) need it."""

    def __init__(self, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Build ``num_envs`` idle slots of ``env_class(**env_kwargs)``."""
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise InvalidParameterError(f'num_envs must be a positive integer, got '
                                        f'{num_envs!r}')
        if env_kwargs.get('render_mode') is not None:
            raise InvalidParameterError(
                f'render_mode={env_kwargs["render_mode"]!r}: batched slots do not render; '
                f'use VectorEnv(..., backend="loop") for per-slot envs that do')
        self.template = template = self.env_class(**env_kwargs)
        inner = template.inner
        self.num_envs = n = int(num_envs)
        self.model = inner.model
        self.frame_skip = int(inner.frame_skip)
        self.observation_space = template.observation_space
        self.action_space = template.action_space
        self.dt = template.dt
        self.noise_scale = template.noise.scale
        self.per_step_noise = template.noise.mode == 'per_step'
        self.region_threshold = template.region_threshold
        self.region_below = template.region_side == 'below'
        self.horizon = template.horizon
        self.init_qpos = inner.init_qpos
        self.init_qvel = inner.init_qvel
        self.reset_noise_scale = inner._reset_noise_scale
        self.datas = [mujoco.MjData(self.model) for _ in range(n)]
        # Views into each MjData, made once: a property access builds a new array each time.
        self._ctrl = [d.ctrl for d in self.datas]
        self._qpos = [d.qpos for d in self.datas]
        self._qvel = [d.qvel for d in self.datas]
        self._every_slot = list(range(n))
        self.rngs: list[np.random.Generator | None] = [None] * n
        """Each slot's np_random: the reset seed, the inner seed and the reward noise."""
        self.inner_rngs: list[np.random.Generator | None] = [None] * n
        """Each slot's inner v5 env generator: the initial-state noise."""
        self.started = np.zeros(n, dtype=bool)
        self.done = np.ones(n, dtype=bool)
        self.steps = np.zeros(n, dtype=np.int64)
        self.entered = np.zeros(n, dtype=bool)
        self.steps_inside = np.zeros(n, dtype=np.int64)
        self.x = np.zeros(n)
        """Each slot's X position (qpos[0]) after its latest reset or step."""

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[np.ndarray, dict[str, Any]]]:
        """Start episodes in ``slots`` as RiskyMujocoEnv.reset does (options are unused)."""
        for i, seed in zip(slots, seeds):
            if seed is not None:
                self.rngs[i] = seeding.np_random(seed)[0]
            if seed is not None or not self.started[i]:
                self.inner_rngs[i] = seeding.np_random(derive_seed(self._rng(i)))[0]
            inner_rng = self.inner_rngs[i]
            if inner_rng is None:                   # restored before any reset: unseeded
                inner_rng = self.inner_rngs[i] = seeding.np_random()[0]
            data = self.datas[i]
            mujoco.mj_resetData(self.model, data)
            qpos, qvel = self._initial_state(inner_rng)
            data.qpos[:] = qpos
            data.qvel[:] = qvel
            mujoco.mj_forward(self.model, data)
        rows = list(slots)
        obs = self._observe(rows, *self._gather(rows))
        self.x[rows] = obs_x = np.array([self._qpos[i][0] for i in rows])
        self.steps[rows] = 0
        self.entered[rows] = False
        self.steps_inside[rows] = 0
        self.done[rows] = False
        self.started[rows] = True
        results = []
        for k, (i, x) in enumerate(zip(rows, obs_x.tolist())):
            info = {'x_position': x, 'in_noisy_region': self._in_region(x)}
            info.update(self._reset_info(i))
            results.append((obs[k], info))
        return results

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step the slots in ``active`` (already validated actions) as RiskyMujocoEnv.step."""
        n = self.num_envs
        count = np.count_nonzero(active)
        if count == 0:
            return SlotSteps(np.zeros((n, *self.observation_space.shape),
                                      self.observation_space.dtype), np.zeros(n),
                             np.zeros(n, dtype=bool), np.zeros(n, dtype=bool),
                             [{} for _ in range(n)])
        every = count == n
        rows: np.ndarray | slice
        if every:                                   # views, not copies, of the slot arrays
            rows, slots = slice(None), self._every_slot
        else:
            rows = np.flatnonzero(active)
            slots = rows.tolist()
        if np.count_nonzero(self.done[rows]):
            raise ResetNeededError(f'{type(self).__name__}: slots '
                                   f'{np.flatnonzero(active & self.done).tolist()} need a '
                                   f'reset first')
        acts = np.ascontiguousarray(actions if every else actions[rows])
        model, frame_skip, datas, ctrls = self.model, self.frame_skip, self.datas, self._ctrl
        step = mujoco.mj_step
        # MjData.ctrl is float64: one conversion for the batch, not one per slot.
        controls = acts.astype(np.float64, copy=False)
        if self.post_constraint:
            post = mujoco.mj_rnePostConstraint
            for i, ctrl in zip(slots, controls):
                ctrls[i][:] = ctrl
                step(model, datas[i], frame_skip)
                post(model, datas[i])
        else:
            for i, ctrl in zip(slots, controls):
                ctrls[i][:] = ctrl
                step(model, datas[i], frame_skip)
        x_before = self.x[rows].copy()
        gathered = self._gather(slots)
        x = gathered[0][:, 0].copy()
        obs, reward, terminated, columns = self._terms(slots, rows, acts, x, x_before,
                                                       *gathered)
        self.x[rows] = x
        steps = self.steps[rows] + 1
        self.steps[rows] = steps
        inside = x < self.region_threshold if self.region_below else x > self.region_threshold
        noise = np.zeros(len(slots))
        if np.count_nonzero(inside):
            where = np.flatnonzero(active)[inside]
            draw = np.flatnonzero(inside)
            if not self.per_step_noise:             # entry mode: the first step inside only
                draw = draw[~self.entered[where]]
            self.entered[where] = True
            self.steps_inside[where] += 1
            for k in draw.tolist():
                noise[k] = float(self.noise_scale * self._rng(slots[k]).standard_normal())
        truncated = ~terminated & (steps >= self.horizon)
        self.done[rows] = terminated | truncated
        columns += [('in_noisy_region', inside.tolist()), ('reward_noise', noise.tolist()),
                    ('visited_noisy_region', self.entered[rows].tolist()),
                    ('steps_in_noisy_region', self.steps_inside[rows].tolist()),
                    ('episode_steps', steps.tolist())]
        keys = [key for key, _ in columns]
        rows_of_values = zip(*(values for _, values in columns))
        if every:
            infos = list(map(dict, map(zip, itertools.repeat(keys), rows_of_values)))
            return SlotSteps(obs, reward + noise, terminated, truncated, infos)
        infos = [{} for _ in range(n)]
        for i, values in zip(slots, rows_of_values):
            infos[i] = dict(zip(keys, values))
        full = np.zeros((n, *obs.shape[1:]), dtype=obs.dtype)
        full[rows] = obs
        out = [np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)]
        for array, part in zip(out, (reward + noise, terminated, truncated)):
            array[rows] = part
        return SlotSteps(full, *out, infos)

    def rng_states(self) -> list[dict[str, Any]]:
        """Return each slot's generators in rng_state()'s layout (that of its gym env)."""
        return [{'np_random': None if rng is None else rng.bit_generator.state,
                 'inner': {'inner': None if inner is None else inner.bit_generator.state},
                 'started': bool(started)}
                for rng, inner, started in zip(self.rngs, self.inner_rngs, self.started)]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put each slot's generators back (restore); the slots are idle afterwards."""
        for i, state in enumerate(states):
            if sorted(state['inner']) != ['inner']:
                raise InvalidParameterError(f'{type(self).__name__}: saved inner envs '
                                            f'{sorted(state["inner"])}, the slots have '
                                            f"['inner']")
            self.rngs[i] = generator_from_state(state['np_random'])
            self.inner_rngs[i] = generator_from_state(state['inner']['inner'])
            if state['started'] is not None:
                self.started[i] = bool(state['started'])
        self.done[:] = True

    def close(self) -> None:
        """Close the template env (the MjData objects go with the object)."""
        self.template.close()

    def _rng(self, i: int) -> np.random.Generator:
        """Return slot i's np_random, created unseeded if it never was (as gymnasium does)."""
        rng = self.rngs[i]
        if rng is None:
            rng = self.rngs[i] = seeding.np_random()[0]
        return rng

    def _in_region(self, x: float) -> bool:
        """Return RiskyMujocoEnv.in_region(x)."""
        return x < self.region_threshold if self.region_below else x > self.region_threshold

    def _initial_state(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw qpos, qvel as the v5 env's reset_model (HalfCheetah's and Ant's way)."""
        scale = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(low=-scale, high=scale, size=self.model.nq)
        qvel = self.init_qvel + scale * rng.standard_normal(self.model.nv)
        return qpos, qvel

    def _gather(self, slots: list[int]) -> tuple[np.ndarray, ...]:
        """Return (qpos, qvel) of ``slots``, one row each; subclasses add what they read."""
        return self._rows(self._qpos, slots), self._rows(self._qvel, slots)

    def _rows(self, views: list[np.ndarray], slots: list[int]) -> np.ndarray:
        """Return the slots' views (one per MjData) copied into one array, a row each."""
        # np.array of a list of arrays copies them several times faster than np.stack.
        return np.array(views if slots == self._every_slot else [views[i] for i in slots])

    def _observe(self, slots: list[int], qpos: np.ndarray, qvel: np.ndarray,
                 *extra: np.ndarray) -> np.ndarray:
        """Return the inner env's _get_obs() of ``slots``, one row each."""
        return np.concatenate((qpos, qvel), axis=1)

    def _reset_info(self, i: int) -> dict[str, Any]:
        """Return the inner env's reset info fields that RiskyMujocoEnv.reset passes on."""
        return {}

    def _terms(self, slots: list[int], rows: np.ndarray | slice, acts: np.ndarray,
               x: np.ndarray, x_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
               *extra: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, Columns]:
        """Return (obs, reward before the noise, terminated, info columns) of a step.

        ``rows`` indexes the stepped slots' rows of the per-slot arrays (a slice when all).
        """
        raise NotImplementedError


class InvertedPendulumSlots(RiskyMujocoSlots):
    """RiskyInvertedPendulumEnv's slots: 1 per balanced step, |angle| > limit ends it."""

    env_class = RiskyInvertedPendulumEnv

    def __init__(self, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Build the slots; the angle limit comes from the template."""
        super().__init__(num_envs, env_kwargs)
        self.angle_limit = self.template.angle_limit

    def _initial_state(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Draw qpos, qvel as InvertedPendulum-v5's reset_model (both uniform)."""
        scale = self.reset_noise_scale
        qpos = self.init_qpos + rng.uniform(size=self.model.nq, low=-scale, high=scale)
        qvel = self.init_qvel + rng.uniform(size=self.model.nv, low=-scale, high=scale)
        return qpos, qvel

    def _terms(self, slots: list[int], rows: np.ndarray | slice, acts: np.ndarray,
               x: np.ndarray, x_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
               *extra: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, Columns]:
        """Return RiskyInvertedPendulumEnv._shape's reward and termination, batched."""
        obs = self._observe(slots, qpos, qvel)
        angle = obs[:, 1]
        fallen = ~np.isfinite(obs).all(axis=1) | (np.abs(angle) > self.angle_limit)
        survive = (~fallen).astype(np.float64)
        return obs, survive, fallen, [('reward_survive', survive.tolist()),
                                      ('angle', angle.tolist()), ('x_position', x.tolist())]


class _LocomotionSlots(RiskyMujocoSlots):
    """HalfCheetah's and Ant's shared part: the distance reward replaces the forward one."""

    def __init__(self, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Build the slots; the reward weights come from the template and its inner env."""
        super().__init__(num_envs, env_kwargs)
        inner = self.template.inner
        self.forward_reward_weight = self.template.forward_reward_weight
        self.inner_forward_weight = inner._forward_reward_weight
        self.ctrl_cost_weight = inner._ctrl_cost_weight
        self.skip_positions = int(inner._exclude_current_positions_from_observation)

    def _distance_reward(self, x: np.ndarray, x_before: np.ndarray) -> np.ndarray:
        """Return _RiskyLocomotionEnv's forward_reward_weight * (|x_t| - |x_{t-1}|) / dt."""
        return self.forward_reward_weight * ((np.abs(x) - np.abs(x_before)) / self.dt)

    def _ctrl_cost(self, acts: np.ndarray) -> np.ndarray:
        """Return the v5 control cost, in the actions' dtype as the v5 env computes it."""
        # np.add.reduce is np.sum without its Python wrapper: the same sums, bit for bit.
        return self.ctrl_cost_weight * np.add.reduce(np.square(acts), axis=1)


class HalfCheetahSlots(_LocomotionSlots):
    """RiskyHalfCheetahEnv's slots: distance reward minus the v5 control cost."""

    env_class = RiskyHalfCheetahEnv

    def _observe(self, slots: list[int], qpos: np.ndarray, qvel: np.ndarray,
                 *extra: np.ndarray) -> np.ndarray:
        """Return HalfCheetah-v5's _get_obs() (X kept unless the kwargs exclude it)."""
        return np.concatenate((qpos[:, self.skip_positions:], qvel), axis=1)

    def _terms(self, slots: list[int], rows: np.ndarray | slice, acts: np.ndarray,
               x: np.ndarray, x_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
               *extra: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, Columns]:
        """Return HalfCheetah-v5's step terms with the distance reward, batched."""
        x_velocity = (x - x_before) / self.dt
        ctrl_cost = self._ctrl_cost(acts)
        inner_reward = self.inner_forward_weight * x_velocity - ctrl_cost
        distance = self._distance_reward(x, x_before)
        distance_list = distance.tolist()
        terminated = np.zeros(len(slots), dtype=bool)
        return (self._observe(slots, qpos, qvel), inner_reward + distance, terminated,
                [('x_position', x.tolist()), ('x_velocity', list(x_velocity)),
                 ('reward_forward', distance_list), ('reward_ctrl', list(-ctrl_cost)),
                 ('reward_distance', distance_list)])


class AntSlots(_LocomotionSlots):
    """RiskyAntEnv's slots: distance, healthy reward, control and contact costs."""

    env_class = RiskyAntEnv
    post_constraint = True

    def __init__(self, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Build the slots; Ant-v5's ranges and weights come from the template's inner env."""
        super().__init__(num_envs, env_kwargs)
        inner = self.template.inner
        self.contact_cost_weight = inner._contact_cost_weight
        self.healthy_reward = inner._healthy_reward
        self.terminate_when_unhealthy = bool(inner._terminate_when_unhealthy)
        self.healthy_z_range = inner._healthy_z_range
        self.contact_force_range = inner._contact_force_range
        self.include_contact_forces = bool(inner._include_cfrc_ext_in_observation)
        body = self.model.body(inner._main_body).id
        self._body_xpos = [d.xpos[body] for d in self.datas]
        self._cfrc_ext = [d.cfrc_ext for d in self.datas]
        self._qpos_xy = [d.qpos[0:2] for d in self.datas]
        self.xy = np.zeros((self.num_envs, 2))
        """Each slot's main-body (x, y) after its latest reset or step (the v5 velocity)."""

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[np.ndarray, dict[str, Any]]]:
        """Start episodes; also keep each slot's main-body position."""
        results = super().reset(slots, seeds, options)
        rows = list(slots)
        self.xy[rows] = self._rows(self._body_xpos, rows)[:, :2]
        return results

    def _gather(self, slots: list[int]) -> tuple[np.ndarray, ...]:
        """Return qpos, qvel, the clipped cfrc_ext (m, nbody, 6) and main-body (x, y)."""
        low, high = self.contact_force_range
        forces = np.clip(self._rows(self._cfrc_ext, slots), low, high)
        xy = self._rows(self._body_xpos, slots)[:, :2]
        return (*super()._gather(slots), forces, xy)

    def _observe(self, slots: list[int], qpos: np.ndarray, qvel: np.ndarray,
                 *extra: np.ndarray) -> np.ndarray:
        """Return Ant-v5's _get_obs(): positions, velocities, contact forces of bodies 1..."""
        parts = [qpos[:, 2 * self.skip_positions:], qvel]
        if self.include_contact_forces:
            parts.append(extra[0][:, 1:].reshape(len(slots), -1))
        return np.concatenate(parts, axis=1)

    def _reset_info(self, i: int) -> dict[str, Any]:
        """Return Ant-v5's reset info: y_position and distance_from_origin."""
        qpos = self._qpos[i]
        return {'y_position': qpos[1],
                'distance_from_origin': self._distances_from_origin([i])[0]}

    def _distances_from_origin(self, slots: list[int]) -> np.ndarray:
        """Return Ant-v5's np.linalg.norm(qpos[0:2], ord=2) of ``slots``, bit for bit.

        For a vector that norm is sqrt(x.dot(x)): the same dot (BLAS, as numpy calls it)
        per slot, one sqrt (correctly rounded either way) for all.
        """
        return np.sqrt(np.array([self._qpos_xy[i].dot(self._qpos_xy[i]) for i in slots]))

    def _terms(self, slots: list[int], rows: np.ndarray | slice, acts: np.ndarray,
               x: np.ndarray, x_before: np.ndarray, qpos: np.ndarray, qvel: np.ndarray,
               *extra: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, Columns]:
        """Return Ant-v5's step terms with the distance reward, batched."""
        forces, xy = extra
        xy_velocity = (xy - self.xy[rows]) / self.dt
        self.xy[rows] = xy
        low, high = self.healthy_z_range
        z = qpos[:, 2]
        healthy = (np.isfinite(qpos).all(axis=1) & np.isfinite(qvel).all(axis=1)
                   & (low <= z) & (z <= high))
        forward = xy_velocity[:, 0] * self.inner_forward_weight
        survive = healthy * self.healthy_reward
        ctrl_cost = self._ctrl_cost(acts)
        contact_cost = self.contact_cost_weight * np.add.reduce(
            np.square(forces).reshape(len(slots), -1), axis=1)
        inner_reward = (forward + survive) - (ctrl_cost + contact_cost)
        terminated = ~healthy & self.terminate_when_unhealthy
        distance = self._distance_reward(x, x_before)
        distance_list = distance.tolist()
        return (self._observe(slots, qpos, qvel, forces), inner_reward + distance, terminated,
                [('x_position', x.tolist()), ('y_position', list(qpos[:, 1])),
                 ('distance_from_origin', list(self._distances_from_origin(slots))),
                 ('x_velocity', list(xy_velocity[:, 0])),
                 ('y_velocity', list(xy_velocity[:, 1])),
                 ('reward_forward', distance_list), ('reward_ctrl', list(-ctrl_cost)),
                 ('reward_contact', list(-contact_cost)), ('reward_survive', list(survive)),
                 ('reward_distance', distance_list)])
