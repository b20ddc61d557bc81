"""The live view: the experiment's topics served, decoded, over Foxglove's WebSocket protocol.

`python -m mixcvar_ros foxglove` (or `ros2 run mixcvar_ros live_view`) next to a running
learner starts a foxglove-sdk server (ws://127.0.0.1:8765 by default); Foxglove connects to
it and shows one JSON channel per field: the metrics rows, each finished episode, and for the
first `slots` env slots their observation, action, reward and w(s), plus the maze's agents in
a 3D scene. config/foxglove_layout.json opens the useful panels.

The step topics are read best-effort and at most `publish_hz` times a second each, skipped
before decoding. In its own process the view still makes the steps go out on DDS; hosted by
the learner (`-p live_view:=true`) it reads them in-process. docs/watching.md has the costs.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.runs.metrics import COLUMNS
from mixcvar_ros.core.runs.build import build_policy
from mixcvar_ros.nodes.exits import Stop
from mixcvar_ros.nodes.params import NodeParam, declare_experiment, declare_node_params
from mixcvar_ros.nodes.peers import add_status_service
from mixcvar_ros.nodes.policy import SHARED, load_learner_weights
from mixcvar_ros.nodes.records import RecordIO
from msg_schemas.records import (INFO_FIELDS, ActionBatch, EpisodeRecord, MetricsRecord,
                                 RewardBatch, ShutdownNotice, StateBatch)

PARAMETERS = (
    NodeParam('port', 8765, 'the WebSocket port Foxglove connects to (0: any free one, logged)',
              low=0, high=65535),
    NodeParam('address', '127.0.0.1', 'the interface the server listens on (loopback: only '
              'this machine; 0.0.0.0 opens it to the network)'),
    NodeParam('slots', 4, 'env slots with their own channels (slot0 .. slot<n-1>)',
              low=1, high=64),
    NodeParam('publish_hz', 20.0, 'most messages a second on each step channel and the scene',
              low=0.1, high=1000.0),
)
# The step topics arrive at thousands a second: a viewer takes the newest and may miss some.
VIEW_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2,
                      reliability=ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)
NUMBER = {'type': ['number', 'null']}          # JSON has no NaN: null is "not reported"
VECTOR = {'type': 'array', 'items': NUMBER}
INTEGER = {'type': 'integer'}


def schema(**properties: dict) -> dict:
    """Return the JSON schema of an object with these properties (what Foxglove completes)."""
    return {'type': 'object', 'properties': properties}


def number(value: Any) -> float | None:
    """Return a JSON number, None for NaN (or inf)."""
    value = float(value)
    return value if math.isfinite(value) else None


class Throttle:
    """Says yes at most `publish_hz` times a second (to read a topic before decoding it)."""

    def __init__(self, rate: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.period = 1.0 / rate
        self.clock = clock
        self.next = 0.0

    def __call__(self) -> bool:
        now = self.clock()
        if now < self.next:
            return False
        self.next = now + self.period
        return True


class LiveViewNode(Node):
    """Serves the experiment's metrics, episodes and first slots to Foxglove."""

    def __init__(self, **kwargs):
        import foxglove

        super().__init__('live_view', **kwargs)
        self.config = cfg = declare_experiment(self, SHARED)
        own = declare_node_params(self, PARAMETERS)
        self.slots, rate = own['slots'], own['publish_hz']
        import sim_bridge.envs
        env = sim_bridge.envs.make(cfg.env_id, **cfg.env_kwargs())
        try:
            obs_space, act_space = env.observation_space, env.action_space
            self.grid = getattr(env.unwrapped, 'grid', None)     # the maze's cells, if a maze
        finally:
            env.close()
        self.mix = cfg.algorithm == 'mix'
        self.policy, _ = build_policy(cfg, obs_space, act_space)
        self.version = -1                # the weights/policy version held (-1: none yet)
        self.logged: dict[str, int] = {}  # channel -> messages logged
        self.stop: Stop | None = None
        self.context_fg = foxglove.Context()
        self.channels = self._make_channels(foxglove)
        try:
            self.server = foxglove.start_server(name=f'mixcvar_ros {cfg.experiment}',
                                                host=own['address'], port=own['port'],
                                                context=self.context_fg)
        except RuntimeError as exc:     # FoxgloveError: port taken, unknown address
            raise ValueError(f'cannot serve on {own["address"]}:{own["port"]}: {exc}') from None
        self.url = f'ws://{own["address"]}:{self.server.port}'
        self.get_logger().info(f'Foxglove live view of {cfg.experiment} on {self.url} '
                               f'(slots 0-{self.slots - 1}, at most {rate:g} Hz a channel)')
        self.io = RecordIO(self)
        for name, on_message in (('state', self.on_state), ('action', self.on_action),
                                 ('reward', self.on_reward)):
            self.io.subscribe(name, on_message, qos=VIEW_QOS, accept=Throttle(rate))
        self.io.subscribe('metrics', self.on_metrics)
        self.io.subscribe('episodes', self.on_episode)
        self.io.subscribe('weights/policy', self.on_policy_weights)
        self.io.subscribe('shutdown', self.on_shutdown)
        add_status_service(self, lambda: {'url': self.url, 'policy_version': self.version,
                                          'logged': dict(self.logged)})

    def _make_channels(self, foxglove: Any) -> dict[str, Any]:
        """Advertise every channel now, so Foxglove lists them before the first message."""
        from foxglove.channels import SceneUpdateChannel

        ctx = self.context_fg
        metrics = {c: NUMBER for c in COLUMNS}
        channels = {
            '/metrics': foxglove.Channel('/metrics', context=ctx, schema=schema(
                source={'type': 'string'}, **metrics)),
            '/episodes': foxglove.Channel('/episodes', context=ctx, schema=schema(
                slot=INTEGER, episode=INTEGER, version=INTEGER, length=INTEGER,
                terminated={'type': 'boolean'}, info={'type': 'object'},
                **{'return': NUMBER})),
        }
        for k in range(self.slots):
            slot = f'/slot{k}'
            channels[f'{slot}/observation'] = foxglove.Channel(
                f'{slot}/observation', context=ctx, schema=schema(
                    seq=INTEGER, episode=INTEGER, step=INTEGER, version=INTEGER, values=VECTOR))
            channels[f'{slot}/action'] = foxglove.Channel(
                f'{slot}/action', context=ctx, schema=schema(seq=INTEGER, version=INTEGER,
                                                             values=VECTOR))
            channels[f'{slot}/reward'] = foxglove.Channel(
                f'{slot}/reward', context=ctx, schema=schema(
                    seq=INTEGER, reward=NUMBER, terminated={'type': 'boolean'},
                    truncated={'type': 'boolean'}, **{f: NUMBER for f in INFO_FIELDS}))
            if self.mix:
                channels[f'{slot}/w'] = foxglove.Channel(
                    f'{slot}/w', context=ctx, schema=schema(seq=INTEGER, w=NUMBER))
            if self.grid is not None:
                channels[f'{slot}/position'] = foxglove.Channel(
                    f'{slot}/position', context=ctx, schema=schema(
                        seq=INTEGER, cell=INTEGER, x=NUMBER, y=NUMBER))
        if self.grid is not None:
            channels['/maze/scene'] = SceneUpdateChannel('/maze/scene', context=ctx)
        return channels

    def log(self, channel: str, message: Any) -> None:
        """Send one message to the connected clients (and count it)."""
        self.channels[channel].log(message)
        self.logged[channel] = self.logged.get(channel, 0) + 1

    # --- the step topics (throttled) ------------------------------------------------------

    def on_state(self, state: StateBatch) -> None:
        """Show per slot the observation (and the maze position), w(s) with the weights held."""
        shown = min(self.slots, len(state.active))
        for k in range(shown):
            self.log(f'/slot{k}/observation', {
                'seq': int(state.seq), 'episode': int(state.episode[k]),
                'step': int(state.step[k]), 'version': int(state.version[k]),
                'values': [number(v) for v in state.obs[k]]})
        if self.grid is not None:
            cells = state.obs[:shown, 0].astype(int)
            for k, cell in enumerate(cells):
                x, y = self.cell_xy(int(cell))
                self.log(f'/slot{k}/position', {'seq': int(state.seq), 'cell': int(cell),
                                                'x': x, 'y': y})
            self.log('/maze/scene', self.scene(cells))
        if self.mix and self.version >= 0:
            obs = state.obs[:shown]
            obs = obs[:, 0] if self.policy.tabular else obs
            with torch.inference_mode():
                w = self.policy.mixture_weight(self.policy.obs_tensor(obs)).numpy()
            for k in range(shown):
                self.log(f'/slot{k}/w', {'seq': int(state.seq), 'w': number(w[k])})

    def on_action(self, action: ActionBatch) -> None:
        """Show per slot the action the policy sent."""
        for k in range(min(self.slots, len(action.version))):
            self.log(f'/slot{k}/action', {'seq': int(action.seq),
                                          'version': int(action.version[k]),
                                          'values': [number(v) for v in action.actions[k]]})

    def on_reward(self, reward: RewardBatch) -> None:
        """Show per slot that stepped its reward, whether the episode ended, the env's info."""
        for k in range(min(self.slots, len(reward.stepped))):
            if reward.stepped[k]:
                self.log(f'/slot{k}/reward', {
                    'seq': int(reward.seq), 'reward': number(reward.reward[k]),
                    'terminated': bool(reward.terminated[k]),
                    'truncated': bool(reward.truncated[k]),
                    **{f: number(v) for f, v in zip(INFO_FIELDS, reward.info[k])}})

    # --- the reliable topics --------------------------------------------------------------

    def on_metrics(self, record: MetricsRecord) -> None:
        """Show one metrics row, column by column."""
        self.log('/metrics', {'source': record.source,
                              **{k: number(v) for k, v in record.values.items()}})

    def on_episode(self, episode: EpisodeRecord) -> None:
        """Show a finished episode: its return and length (of every slot, not only the first)."""
        info = {k: (number(v) if isinstance(v, (int, float)) and not isinstance(v, bool)
                    else v) for k, v in episode.info.items()}
        self.log('/episodes', {'slot': int(episode.slot), 'episode': int(episode.episode),
                               'version': int(episode.version),
                               'return': number(np.sum(episode.rewards)),
                               'length': int(len(episode.rewards)),
                               'terminated': bool(episode.terminated), 'info': info})

    def on_policy_weights(self, blob: bytes) -> None:
        """Hold the learner's newest weights, for w(s)."""
        try:
            info = load_learner_weights(self.policy, blob, self.mix)
        except CheckpointError as exc:
            self.io.dropped.drop('weights/policy', str(exc))
            return
        self.version = info.version

    def on_shutdown(self, notice: ShutdownNotice) -> None:
        """Keep serving: what was shown stays on screen until the user stops the view."""
        self.get_logger().info(f'the learner ended the experiment ({notice.reason}); still '
                               f'serving {self.url} until stopped')

    # --- the maze scene -------------------------------------------------------------------

    def cell_xy(self, cell: int) -> tuple[float, float]:
        """Return a maze cell's centre: x to the right, y up (row 0 is the top row)."""
        row, col = divmod(cell, self.grid.cols)
        return float(col), float(self.grid.rows - 1 - row)

    def scene(self, cells: np.ndarray) -> Any:
        """Return the maze (walls, red, start, goal) and one sphere per shown slot."""
        from foxglove.messages import (Color, CubePrimitive, Pose, Quaternion, SceneEntity,
                                       SceneUpdate, SpherePrimitive, TextPrimitive, Vector3)

        def pose(x: float, y: float, z: float) -> Pose:
            return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(w=1.0))

        grid = self.grid
        tiles = [(cell, Color(r=0.16, g=0.16, b=0.16, a=1.0), 0.6) for cell in grid.walls]
        tiles += [(cell, Color(r=0.82, g=0.2, b=0.2, a=1.0), 0.05) for cell in grid.red]
        tiles += [(grid.goal, Color(r=0.24, g=0.67, b=0.31, a=1.0), 0.05),
                  (grid.start, Color(r=0.7, g=0.7, b=0.78, a=1.0), 0.05)]
        cubes = [CubePrimitive(pose=pose(*self.cell_xy(cell), height / 2),
                               size=Vector3(x=0.96, y=0.96, z=height), color=colour)
                 for cell, colour, height in tiles]
        spheres, labels = [], []
        for k, cell in enumerate(cells):
            x, y = self.cell_xy(int(cell))
            # Slots on one cell sit side by side rather than inside each other.
            dx = 0.3 * math.cos(2 * math.pi * k / max(len(cells), 1)) if len(cells) > 1 else 0
            dy = 0.3 * math.sin(2 * math.pi * k / max(len(cells), 1)) if len(cells) > 1 else 0
            spheres.append(SpherePrimitive(pose=pose(x + dx, y + dy, 0.25),
                                           size=Vector3(x=0.3, y=0.3, z=0.3),
                                           color=Color(r=0.16, g=0.35, b=0.86, a=1.0)))
            labels.append(TextPrimitive(pose=pose(x + dx, y + dy, 0.55), billboard=True,
                                        font_size=14.0, scale_invariant=True,
                                        color=Color(r=0, g=0, b=0, a=1.0), text=str(k)))
        return SceneUpdate(entities=[
            SceneEntity(frame_id='maze', id='maze', cubes=cubes),
            SceneEntity(frame_id='maze', id='agents', spheres=spheres, texts=labels)])

    def destroy_node(self) -> None:
        """Stop the server (clients see it close), then the node."""
        server = getattr(self, 'server', None)
        if server is not None:
            server.stop()
            self.server = None
        super().destroy_node()


def live_layout() -> Any:
    """Return the Foxglove layout of config/foxglove_layout.json (the view of slot 0)."""
    import foxglove.layouts as fl

    def plot(title: str, *series: tuple[str, str], x: str | None = None) -> Any:
        axis = {} if x is None else {'x_axis_val': 'custom', 'x_axis_label': x.split('.')[-1],
                                     'x_axis_path': fl.PlotXAxisPath(value=x, enabled=True)}
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[
            fl.PlotSeries(value=path, label=label) for path, label in series], **axis))

    def row(*panels: Any) -> Any:
        return fl.SplitContainer(direction='row', items=[fl.SplitItem(content=p)
                                                         for p in panels])

    return fl.Layout(content=fl.SplitContainer(direction='column', items=[
        fl.SplitItem(content=row(
            plot('Return per update', ('/metrics.mean_return', 'mean return'),
                 ('/metrics.cvar_return', 'CVaR_alpha'), x='/metrics.update'),
            plot('Risk-averse rate and mean w', ('/metrics.risk_averse_rate', 'risk-averse'),
                 ('/metrics.mean_w', 'mean w(s)'), x='/metrics.update'),
            plot('Episode returns', ('/episodes.return', 'return')))),
        fl.SplitItem(content=row(
            fl.ThreeDeePanel(title='Maze: slots 0-3', config=fl.ThreeDeeConfig(
                topics={'/maze/scene': fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
                follow_tf='maze', camera_state=fl.ThreeDeeCameraState(
                    perspective=False, distance=9.0, target=[2.5, 2.5, 0.0],
                    phi=0.0, theta_offset=0.0))),
            plot('Slot 0', ('/slot0/reward.reward', 'reward'), ('/slot0/w.w', 'w(s)'),
                 ('/slot0/action.values[0]', 'action[0]')),
            fl.RawMessagesPanel(title='Last metrics row',
                                config=fl.RawMessagesConfig(topic_path='/metrics')))),
    ]))


def main(args: list[str] | None = None) -> int:
    """Run the live view until SIGINT / SIGTERM; --write-layout FILE writes the layout."""
    argv = list(sys.argv if args is None else args)
    if '--write-layout' in argv:
        at = argv.index('--write-layout')
        if at + 1 >= len(argv):
            sys.stderr.write('live_view: --write-layout needs a file name\n')
            return 2
        Path(argv[at + 1]).write_text(live_layout().to_json() + '\n')
        return 0
    from mixcvar_ros.nodes.launch import run_node
    return run_node(LiveViewNode, argv, 'live_view', __doc__)


if __name__ == '__main__':
    sys.exit(main())
