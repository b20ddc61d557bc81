"""In-process delivery: the LocalBus's bookkeeping of the DDS copies it expects."""

from mixcvar_ros.nodes.bus import LocalBus


def test_no_awaited_copy_is_forgotten_however_many_a_turn_publishes():
    bus = LocalBus()
    weights, states = bus.add_dds_reader('/weights/policy'), bus.add_dds_reader('/state')
    bus.expect_echo('/weights/policy', b'weights v3')
    for i in range(5000):           # a long executor turn: far more than any fixed window
        bus.expect_echo('/state', b'state %d' % i)
    assert bus.is_echo(states, b'state 0')
    # A later copy retires the earlier ones: DDS dropped them on the way (keep-last).
    assert bus.is_echo(states, b'state 10')
    assert bus.echoes == {'/weights/policy': 1, '/state': 4989}
    # The weights' late copy is still known as an echo, not taken as new (older) weights.
    assert bus.is_echo(weights, b'weights v3')
    assert not bus.is_echo(weights, b'weights v3')     # once per local reader
    assert not bus.is_echo(states, b'state 5')         # retired: an outside copy is news
    assert set(bus.echoes) == {'/state'}


def test_each_local_reader_awaits_its_own_copy():
    bus = LocalBus()
    first, second = bus.add_dds_reader('/state'), bus.add_dds_reader('/state')
    bus.expect_echo('/state', b'state 1')
    assert bus.is_echo(first, b'state 1') and not bus.is_echo(first, b'state 1')
    assert bus.echoes == {'/state': 1}
    assert bus.is_echo(second, b'state 1')
    assert not bus.echoes
