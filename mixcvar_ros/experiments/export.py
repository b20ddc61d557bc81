"""`python -m mixcvar_ros export --checkpoint DIR --format onnx --out FILE`: a policy elsewhere.

Writes the run's policy (MIX: both components and w; SAC's actor; DRL's acting module) as an
ONNX model with its layout (the environment's observation and action names, the action box),
version and training run in the metadata, then checks it: onnxruntime's outputs against
torch's on --check seeded observations (default 1000, from episodes of the policy in its
environment), both fed the same noise, printing the largest difference of each output. Fails
(exit 1) when the deterministic actions differ by more than --tolerance (default 1e-5). The
controller (`python -m mixcvar_ros controller`) runs the file; docs/deploy.md has its inputs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium
import numpy as np
import torch

from mixcvar_ros.core.errors import CheckpointError, CoreInputError
from mixcvar_ros.deploy.policy import Layout

# Components of an off-policy run's policy.safetensors (core.runs.offpolicy.ACTING_COMPONENT).
OFF_POLICY_COMPONENTS = ('sac_actor', 'drl_acting')


class Exportable(NamedTuple):
    """A saved policy ready to export: its config, module, layout, metadata and observations."""

    cfg: Any                          # the run's ExperimentConfig
    module: Any                       # core.models.export.ExportedPolicy
    layout: Layout
    metadata: dict[str, Any]
    observations: Any                 # (count, seed) -> observations of seeded episodes


def mujoco_observation_names(env: gymnasium.Env, size: int) -> tuple[str, ...] | None:
    """Return names of a MuJoCo env's observation entries (joints' qpos, qvel, cfrc_ext).

    The v5 envs observe qpos (less the first 0-2 root coordinates), qvel, and Ant's contact
    forces; None when `size` fits none of those.
    """
    model = env.unwrapped.model
    qpos: list[str] = []
    qvel: list[str] = []
    for j in range(model.njnt):
        name, kind = model.joint(j).name, int(model.jnt_type[j])
        if kind == 0:         # free: position and quaternion; linear and angular velocity
            qpos += [f'{name}.pos.{a}' for a in 'xyz'] + [f'{name}.quat.{a}' for a in 'wxyz']
            qvel += [f'{name}.linvel.{a}' for a in 'xyz'] + [f'{name}.angvel.{a}' for a in 'xyz']
        elif kind == 1:       # ball
            qpos += [f'{name}.quat.{a}' for a in 'wxyz']
            qvel += [f'{name}.angvel.{a}' for a in 'xyz']
        else:                 # slide, hinge
            qpos.append(f'{name}.position')
            qvel.append(f'{name}.velocity')
    contact = [f'{model.body(b).name}.cfrc_ext[{i}]' for b in range(1, model.nbody)
               for i in range(6)]
    for extra in ([], contact):
        dropped = len(qpos) + len(qvel) + len(extra) - size
        if 0 <= dropped <= 2:
            return tuple(qpos[dropped:] + qvel + extra)
    return None


def env_layout(env: gymnasium.Env) -> Layout:
    """Return the layout of an environment: names of its observation and action entries."""
    obs_space, act_space = env.observation_space, env.action_space
    model = getattr(env.unwrapped, 'model', None)
    if isinstance(obs_space, gymnasium.spaces.Discrete):
        observation: tuple[str, ...] = ('state',)
    else:
        size = int(np.prod(obs_space.shape))
        observation = (mujoco_observation_names(env, size) if model is not None else None) \
            or tuple(f'obs[{i}]' for i in range(size))
    if isinstance(act_space, gymnasium.spaces.Discrete):
        return Layout(observation, ('action',), n_actions=int(act_space.n))
    width = int(np.prod(act_space.shape))
    names = (tuple(model.actuator(i).name for i in range(model.nu))
             if model is not None and model.nu == width
             else tuple(f'action[{i}]' for i in range(width)))
    return Layout(observation, names, tuple(float(v) for v in act_space.low.reshape(-1)),
                  tuple(float(v) for v in act_space.high.reshape(-1)))


def observations(cfg, policy, count: int, seed: int) -> np.ndarray:
    """Return `count` observations from seeded episodes of the policy (sampled actions)."""
    from mixcvar_ros.core.data.collect import EpisodeCollector
    from sim_bridge.vector import VectorEnv

    env = VectorEnv(cfg.env_id, 8, seed, cfg.env_kwargs())
    found: list[np.ndarray] = []
    try:
        collector = EpisodeCollector(env, policy, seed)
        while sum(len(o) for o in found) < count:
            found += [e.observations for e in collector.collect(8)]
    finally:
        env.close()
    return np.concatenate(found)[:count]


def actor_observations(actor, version: int, count: int, seed: int) -> np.ndarray:
    """Return `count` observations from seeded episodes of an off-policy actor."""
    from mixcvar_ros.core.data.collect import rollout_actor
    from sim_bridge.vector import VectorEnv

    env = VectorEnv(actor.cfg.env_id, 8, seed, actor.cfg.env_kwargs())
    found: list[np.ndarray] = []
    try:
        while sum(len(o) for o in found) < count:
            found += [e.observations for e in rollout_actor(actor, env, 8, version,
                                                            seed + len(found))]
    finally:
        env.close()
    return np.concatenate(found)[:count]


def off_policy_settings(run_dir: Path) -> dict | None:
    """Return the settings of an off-policy run's resume state (None if it has none)."""
    from mixcvar_ros.core.runs.offpolicy import resume_state_path
    from mixcvar_ros.core.runs.runstate import load_state

    path = resume_state_path(run_dir)
    return load_state(path, 'offpolicy')['config'] if path.exists() else None


def load_actor(checkpoint: Path, experiment: str | None, algorithm: str | None,
               overrides: Sequence[str]):
    """Return (config, OffPolicyActor with its weights, BlobInfo, file) of an off-policy run."""
    from mixcvar_ros.core.models.actor import OffPolicyActor
    from mixcvar_ros.experiments.evaluate import find_policy, run_settings, saved_config
    from sim_bridge.envs import make

    policy_file, run_dir = find_policy(checkpoint)
    cfg = saved_config(run_dir, run_settings(run_dir) or off_policy_settings(run_dir),
                       experiment, algorithm, overrides)
    probe = make(cfg.env_id, **cfg.env_kwargs())
    try:
        actor = OffPolicyActor(cfg, probe.observation_space, probe.action_space)
    finally:
        probe.close()
    return cfg, actor, actor.load_file(str(policy_file)), policy_file


def load_exportable(checkpoint: Path, experiment: str | None = None,
                    algorithm: str | None = None, overrides: Sequence[str] = (),
                    sampling: bool = True) -> Exportable:
    """Return a saved policy (episodic or off-policy) as an Exportable."""
    from mixcvar_ros.core.models.export import ExportedPolicy
    from mixcvar_ros.core.runs.checkpoint import read_checkpoint_info
    from mixcvar_ros.experiments.evaluate import find_policy, load_saved_policy
    from sim_bridge.envs import make

    policy_file, run_dir = find_policy(checkpoint)
    component = read_checkpoint_info(policy_file).component
    if component in OFF_POLICY_COMPONENTS:
        cfg, actor, info, policy_file = load_actor(checkpoint, experiment, algorithm, overrides)
        steps = max(info.version, 0) * cfg.weights_every_steps
        epsilon = actor.agent.epsilon(steps) if hasattr(actor.agent, 'epsilon') else 0.0
        module = ExportedPolicy(actor.module if cfg.algorithm == 'sac' else actor.agent,
                                sampling, epsilon)
        version = info.version

        def sample(count: int, seed: int) -> np.ndarray:
            return actor_observations(actor, version, count, seed)
    else:
        cfg, policy, info, policy_file = load_saved_policy(checkpoint, experiment, algorithm,
                                                           overrides)
        module = ExportedPolicy(policy, sampling)

        def sample(count: int, seed: int) -> np.ndarray:
            return observations(cfg, policy, count, seed)
    probe = make(cfg.env_id, **cfg.env_kwargs())
    try:
        layout = env_layout(probe)
    finally:
        probe.close()
    metadata = {'version': info.version, 'experiment': cfg.experiment,
                'algorithm': cfg.algorithm, 'env': cfg.env_id, 'seed': cfg.seed,
                'run': str(run_dir.resolve()), 'source': str(policy_file), 'gamma': cfg.gamma}
    return Exportable(cfg, module, layout, metadata, sample)


def main(argv: list[str] | None = None) -> int:
    """Export and check; 0 when the check passes, 1 when it does not, 2 on bad arguments."""
    parser = argparse.ArgumentParser(prog='python -m mixcvar_ros export',
                                     description=__doc__.split('\n\n')[1])
    parser.add_argument('--checkpoint', required=True, type=Path,
                        help='a run directory, its checkpoints/, or a policy.safetensors')
    parser.add_argument('--format', choices=('onnx',), default='onnx',
                        help='the model format (default onnx)')
    parser.add_argument('--out', required=True, type=Path, metavar='FILE',
                        help='the model file to write')
    parser.add_argument('--no-sampling', action='store_true',
                        help='leave out the noise inputs and sampled_action (deterministic '
                             'action only)')
    parser.add_argument('--check', type=int, default=1000, metavar='N',
                        help='observations compared between onnxruntime and torch '
                        '(default 1000)')
    parser.add_argument('--tolerance', type=float, default=1e-5,
                        help='largest difference of the deterministic actions that passes '
                        '(default 1e-5)')
    parser.add_argument('--seed', type=int, default=0,
                        help='seed of the episodes the observations come from (default 0)')
    parser.add_argument('--experiment', metavar='DOMAIN',
                        help='the domain, for a checkpoint without a run state beside it')
    parser.add_argument('--algorithm',
                        help='the algorithm that made the checkpoint, with --experiment')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='NAME=VALUE', help='replace one of the run\'s settings '
                        '(repeatable)')
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    from mixcvar_ros.core.models.export import compare, export_onnx

    try:
        if args.check < 1:
            raise CoreInputError('--check must be >= 1')
        found = load_exportable(args.checkpoint, args.experiment, args.algorithm,
                                args.overrides, not args.no_sampling)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        export_onnx(found.module, args.out, found.metadata, found.layout)
        torch.manual_seed(args.seed)
        obs = found.observations(args.check, args.seed)
        differences = compare(args.out, found.module, obs, seed=args.seed)
    except (CoreInputError, CheckpointError, OSError) as exc:
        sys.stderr.write(f'export: {exc}\n')
        return 2
    cfg, module = found.cfg, found.module
    worst = max(differences.values())
    print(f'wrote {args.out} ({cfg.experiment} / {cfg.algorithm}, version '
          f'{found.metadata["version"]}); inputs {", ".join(module.input_names)}; '
          f'onnxruntime against torch on {len(obs)} observations:')
    for name, diff in differences.items():
        print(f'  {name}: largest difference {diff:.3g}')
    print(f'largest difference {worst:.3g} (deterministic actions: '
          f'{differences["action"]:.3g}, tolerance {args.tolerance:g})')
    return 0 if differences['action'] <= args.tolerance else 1


if __name__ == '__main__':
    sys.exit(main())
