"""In-process delivery: the LocalBus's bookkeeping of the DDS copies it expects."""

from mixcvar_ros.nodes.bus import LocalBus


def test_a_burst_on_one_topic_does_not_forget_another_topics_echo():
    bus = LocalBus()
    bus.dds_readers.update({'/weights/policy': 1, '/state': 1})
    bus.expect_echo('/weights/policy', b'weights v3')
    for i in range(bus.MAX_ECHOES + 10):
        bus.expect_echo('/state', b'state %d' % i)
    assert not bus.is_echo('/state', b'state 0')     # the oldest states' copies are forgotten
    assert bus.is_echo('/state', b'state 10')
    # The weights' late copy is still known as an echo, not taken as new (older) weights.
    assert bus.is_echo('/weights/policy', b'weights v3')
    assert not bus.is_echo('/weights/policy', b'weights v3')     # once per local reader
    assert set(bus.echoes) == {'/state'}
