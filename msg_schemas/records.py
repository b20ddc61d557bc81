"""The records that travel between the nodes, one NamedTuple per topic.

These are plain containers (numpy arrays and Python scalars, no rclpy): `msg_schemas.codec`
maps each onto a std_msgs message and back, validating every field on the way.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Columns of RewardBatch.info, in order. NaN means the env did not report the value.
# landing_side: -1 left, +1 right, 0 not landed.
INFO_FIELDS = ('in_noisy_region', 'x_position', 'risk_averse', 'landing_side')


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


class RewardBatch(NamedTuple):
    """Outcome of one sim step for all B slots (topic 'reward', Float64MultiArray)."""

    seq: int
    stepped: np.ndarray         # (B,) bool: slot stepped at this seq
    reward: np.ndarray          # (B,) float64 (finite for stepped slots; 0 for the others)
    terminated: np.ndarray      # (B,) bool
    truncated: np.ndarray       # (B,) bool
    next_obs: np.ndarray        # (B, obs_dim) float64: obs after the step (final obs if ended)
    info: np.ndarray            # (B, len(INFO_FIELDS)) float64, NaN = not reported


class CollectRequest(NamedTuple):
    """A learner's request for N new episodes (topic 'collect', Int64MultiArray)."""

    request_id: int             # increases by one per request
    version: int                # policy version the episodes must come from
    neutral_version: int
    episodes: int               # N, episodes to start (>= 1)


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


class IQLRequest(NamedTuple):
    """The learner asks iql for a new pi_neutral (topic 'iql_request', Int64MultiArray)."""

    update: int                 # learner update count m that triggered it
    episodes: int               # total episodes the learner had consumed by then
    neutral_version: int        # the pi_neutral version the answer must carry
