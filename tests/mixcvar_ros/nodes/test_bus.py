"""In-process delivery: the LocalBus's bookkeeping of the DDS copies it expects."""

import pytest

from mixcvar_ros.nodes.bus import LocalBus, TURN_ENV, turn_seconds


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


def test_the_turn_length_comes_from_the_environment_or_is_refused_by_name():
    assert turn_seconds({}) == LocalBus.TURN_S == 0.05
    assert turn_seconds({TURN_ENV: '0.2'}) == 0.2
    for bad in ('0', '-1', 'fast', 'nan', '11'):
        with pytest.raises(ValueError, match=f"MIXCVAR_BUS_TURN_S must be seconds in "
                                             f"\\(0, 10\\], got '{bad}'"):
            turn_seconds({TURN_ENV: bad})
