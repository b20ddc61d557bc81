"""The records that travel between the nodes, one NamedTuple per topic.

These are plain containers (numpy arrays and Python scalars, no rclpy): `msg_schemas.codec`
maps each onto a std_msgs message and back, validating every field on the way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

# A step's seq: epoch * 2**40 + incarnation * 2**32 + counter (all exact in float64). The epoch is
# the learner's (CollectRequest.epoch); the incarnation counts the bridge's starts without a
# state to resume from; the counter counts the states it published. Seqs never repeat in a run.
SEQ_EPOCH_SHIFT, SEQ_INCARNATION_SHIFT = 40, 32
MAX_EPOCH, MAX_INCARNATION = 2 ** 13 - 1, 2 ** 8 - 1


def make_seq(epoch: int, incarnation: int, counter: int) -> int:
    """Return the seq of the counter-th state of a bridge incarnation in a learner epoch."""
    return (epoch << SEQ_EPOCH_SHIFT) | (incarnation << SEQ_INCARNATION_SHIFT) | counter


def seq_epoch(seq: int) -> int:
    """Return the learner epoch a step's seq belongs to."""
    return seq >> SEQ_EPOCH_SHIFT


def seq_stream(seq: int) -> int:
    """Return a seq without its epoch: the same for a step and its redo in a resumed run."""
    return seq & ((1 << SEQ_EPOCH_SHIFT) - 1)


# Columns of RewardBatch.info, in order. NaN means the env did not report the value.
# landing_side: -1 left, +1 right, 0 not landed.
BASE_INFO_FIELDS = ('in_noisy_region', 'x_position', 'risk_averse', 'landing_side')
# The Driving Game's, after them: leader-action counts of the drawn sequence, the episode's
# context (leader probabilities, the sampler's tag) and what a user watches.
DRIVING_INFO_FIELDS = (
    'leader_nothing', 'leader_accelerate', 'leader_decelerate', 'leader_hard_brake',
    'leader_turn', 'context_p_nothing', 'context_p_accelerate', 'context_p_decelerate',
    'context_p_hard_brake', 'context_p_turn', 'context_tag', 'collisions', 'no_return', 'dx')
# A reward record's info has the base columns (every env but the Driving Game) or all of them.
INFO_FIELDS = BASE_INFO_FIELDS + DRIVING_INFO_FIELDS


# Columns of CollectRequest.contexts: the Driving Game's leader probabilities (parts per 1e9),
# the sampler's tag and the episode length in ms (0: the env's own; CeSoR's curriculum).
CONTEXT_FIELDS = ('p_nothing', 'p_accelerate', 'p_decelerate', 'p_hard_brake', 'p_turn', 'tag',
                  'episode_len_ms')
CONTEXT_PROBS = 5              # the first columns are the probabilities
CONTEXT_SCALE = 10 ** 9        # probabilities travel as integers: parts per billion


def context_rows(contexts: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """Return CollectRequest.contexts of reset contexts (leader_probs, tag, episode_len in s)."""
    rows = np.zeros((len(contexts), len(CONTEXT_FIELDS)), dtype=np.int64)
    for i, context in enumerate(contexts):
        parts = np.rint(np.asarray(context['leader_probs'], dtype=np.float64) * CONTEXT_SCALE)
        parts[np.argmax(parts)] += CONTEXT_SCALE - parts.sum()    # rounding: sum exactly 1e9
        rows[i, :CONTEXT_PROBS] = parts
        rows[i, CONTEXT_PROBS] = int(context.get('tag', 0))
        rows[i, CONTEXT_PROBS + 1] = round(1000 * float(context.get('episode_len', 0)))
    return rows


def row_contexts(rows: np.ndarray) -> list[dict[str, Any]]:
    """Return the reset contexts (env reset options) of checked CollectRequest.contexts rows."""
    contexts = []
    for row in np.asarray(rows).tolist():
        context = {'leader_probs': tuple(p / CONTEXT_SCALE for p in row[:CONTEXT_PROBS]),
                   'tag': row[CONTEXT_PROBS]}
        if row[CONTEXT_PROBS + 1]:
            context['episode_len'] = row[CONTEXT_PROBS + 1] / 1000
        contexts.append(context)
    return contexts


class StateBatch(NamedTuple):
    """Observations of all B env slots at one sim step (topic 'state', Float64MultiArray)."""

    seq: int                    # sim step sequence number (one per message, >= 0)
    active: np.ndarray          # (B,) bool: slot is inside an episode and needs an action
    episode: np.ndarray         # (B,) int64: per-slot episode index (-1 before the first)
    step: np.ndarray            # (B,) int64: steps already taken in that episode
    version: np.ndarray         # (B,) int64: policy version required for the episode (-1 = any)
    neutral_version: int        # pi_neutral version required (-1 = any)
    obs: np.ndarray             # (B, obs_dim) float64, finite


class ActionBatch(NamedTuple):
    """Actions for all B slots, answering one StateBatch (topic 'action', Float64MultiArray)."""

    seq: int                    # the state seq these actions answer
    version: np.ndarray         # (B,) int64: policy version of each action (-1 for idle slots)
    neutral_version: int
    actions: np.ndarray         # (B, act_dim) float64, finite; discrete: act_dim 1 (the index)
    k: np.ndarray | None = None  # (B,) float64: DRL-lim's tracking variable per slot, if any


class RewardBatch(NamedTuple):
    """Outcome of one sim step for all B slots (topic 'reward', Float64MultiArray)."""

    seq: int
    stepped: np.ndarray         # (B,) bool: slot stepped at this seq
    reward: np.ndarray          # (B,) float64 (finite for stepped slots; 0 for the others)
    terminated: np.ndarray      # (B,) bool
    truncated: np.ndarray       # (B,) bool
    next_obs: np.ndarray        # (B, obs_dim) float64: obs after the step (final obs if ended)
    info: np.ndarray            # (B, k) float64, the first k INFO_FIELDS; NaN = not reported


class CollectRequest(NamedTuple):
    """A learner's request for N new episodes (topic 'collect', Int64MultiArray)."""

    request_id: int             # increases by one per request of an epoch (from 1)
    version: int                # policy version the episodes must come from
    neutral_version: int
    episodes: int               # N, episodes to start (>= 1)
    epoch: int = 0              # the learner's incarnation: +1 each time the run is resumed
    checkpoint: int = 0         # 1: the learner checkpointed; save your state before serving
    # (episodes, len(CONTEXT_FIELDS)) int64, the reset context of each episode in the order
    # they start (leader probabilities in parts per 1e9, summing to 1e9, and the sampler's
    # tag); None: every episode from the env's own distribution.
    contexts: np.ndarray | None = None


class EpisodeRecord(NamedTuple):
    """One completed episode of one slot (topic 'episodes', UInt8MultiArray of safetensors)."""

    slot: int
    episode: int                # the slot's episode index
    version: int
    neutral_version: int
    observations: np.ndarray    # (T, obs_dim) float64
    actions: np.ndarray         # (T, act_dim) float64
    rewards: np.ndarray         # (T,) float64
    final_observation: np.ndarray  # (obs_dim,) float64
    terminated: bool
    info: dict                  # JSON-serialisable episode-level facts
    epoch: int = 0              # the learner epoch of the collect request it answers


class IQLRequest(NamedTuple):
    """The learner asks iql for a new pi_neutral (topic 'iql_request', Int64MultiArray)."""

    update: int                 # learner update count m that triggered it
    episodes: int               # total episodes the learner had consumed by then
    neutral_version: int        # the pi_neutral version the answer must carry
    epoch: int = 0              # the learner's incarnation (see CollectRequest)


class MetricsRecord(NamedTuple):
    """One metrics.csv row of a learner (topic 'metrics', diagnostic_msgs/DiagnosticArray)."""

    source: str                 # '<experiment>/<algorithm>/seed<k>': the run the row is of
    values: dict                # column -> float (NaN where the run has no value)


class ShutdownNotice(NamedTuple):
    """The learner ended the experiment (topic 'shutdown', std_msgs/String of JSON)."""

    reason: str                 # 'budget reached', 'stopped by signal', 'peer missing: ...'
    update: int                 # the learner's update count when it ended
    epoch: int = 0
