"""transition_steps: it indexes the graph's topics and types; steps wait as in the rollout."""

from __future__ import annotations

import inspect

from mixcvar_ros.core.data.assembler import EpisodeAssembler
from mixcvar_ros.store import transition_steps
from msg_schemas.qos import TOPICS, type_name


def test_the_indexed_topics_and_types_are_the_graphs():
    assert transition_steps.ROLES == (TOPICS['StateBatch'], TOPICS['ActionBatch'],
                                      TOPICS['RewardBatch'])
    assert transition_steps.COLLECT_TOPIC == TOPICS['CollectRequest']
    assert {type_name(role) for role in transition_steps.ROLES} == {transition_steps.TABLE_TYPE}
    assert transition_steps.REQUEST_TYPE == type_name('collect')


def test_steps_wait_for_their_parts_as_long_as_the_rollouts_assembler():
    default = inspect.signature(EpisodeAssembler).parameters['max_pending'].default
    assert transition_steps.MAX_PENDING == default
