"""TransitionIndex: exact transitions, uniform sampling, live refresh, damaged files, memory."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.store import BagWriter, StoreError, qos_profile_yaml
from mixcvar_ros.store.transition_steps import StepIndexer
from mixcvar_ros.store.transitions import (
    BagNotFoundError,
    EmptyIndexError,
    NoTransitionTopicsError,
    TransitionIndex,
)
from msg_schemas import codec
from msg_schemas.qos import offered_qos_yaml, qos_for
from msg_schemas.records import (ActionBatch, CollectRequest, INFO_FIELDS, RewardBatch,
                                 StateBatch)

F64 = 'std_msgs/msg/Float64MultiArray'
I64 = 'std_msgs/msg/Int64MultiArray'
KEYS = ('obs', 'actions', 'rewards', 'next_obs', 'terminals')


class Step(NamedTuple):
    """The three serialized messages of one seq and the transitions they make."""

    seq: int
    state: bytes
    action: bytes
    reward: bytes
    transitions: list[dict]


def make_steps(n: int, batch: int = 3, obs_dim: int = 3, act_dim: int = 2,
               episode_len: int = 5, idle_slot_every: int = 4, start: int = 0) -> list[Step]:
    """Make steps whose values name their (seq, slot): exact in float32, all distinct.

    Slot i's episodes are ``episode_len + i`` steps long; even episodes end terminated, odd
    ones truncated. The last slot idles (does not step) at every ``idle_slot_every``-th seq.
    """
    steps = []
    step_in_episode = np.zeros(batch, int)
    episode = np.zeros(batch, int)
    cols_o, cols_a = np.arange(obs_dim) / 4, np.arange(act_dim) / 8
    for seq in range(start, start + n):
        slots = np.arange(batch)
        active = np.ones(batch, bool)
        if idle_slot_every and seq % idle_slot_every == idle_slot_every - 1:
            active[-1] = False
        obs = seq + 1000 * slots[:, None] + cols_o
        actions = -(seq + 1000 * slots[:, None]) - cols_a
        version = seq // 7 + slots
        ends = active & (step_in_episode == episode_len + slots - 1)
        terminated = ends & (episode % 2 == 0)
        truncated = ends & (episode % 2 == 1)
        reward = np.where(active, seq / 2 + slots, 0.0)
        next_obs = obs + 0.5
        state = codec.encode_state(StateBatch(seq, active, episode.copy(),
                                              step_in_episode.copy(), version, -1, obs))
        action = codec.encode_action(ActionBatch(seq, np.where(active, version, -1), -1,
                                                 actions))
        info = np.full((batch, len(INFO_FIELDS)), np.nan)
        info[:, 1] = obs[:, 0]
        rew = codec.encode_reward(RewardBatch(seq, active, reward, terminated, truncated,
                                              next_obs, info))
        rows = [dict(obs=obs[i], actions=actions[i], rewards=reward[i], next_obs=next_obs[i],
                     terminals=bool(terminated[i]), slot=i, seq=seq,
                     episode=int(episode[i]), version=int(version[i]))
                for i in range(batch) if active[i]]
        steps.append(Step(seq, serialize_message(state), serialize_message(action),
                          serialize_message(rew), rows))
        step_in_episode = np.where(active, step_in_episode + 1, step_in_episode)
        step_in_episode[ends] = 0
        episode[ends] += 1
    return steps


def open_writer(path: Path, ns: str = '/exp', **options) -> BagWriter:
    """Open a BagWriter with the rollout node's recorded topics."""
    writer = BagWriter(path, **options)
    for name in ('state', 'action', 'reward'):
        writer.add_topic(f'{ns}/{name}', F64, offered_qos_yaml(qos_for(name)))
    writer.add_topic(f'{ns}/collect', I64, offered_qos_yaml(qos_for('collect')))
    return writer


def write_step(writer: BagWriter, step: Step, ns: str = '/exp',
               parts: tuple[str, ...] = ('state', 'action', 'reward')) -> None:
    """Write (some of) one step's messages as the rollout records them."""
    for name in parts:
        writer.write(f'{ns}/{name}', getattr(step, name), 1000 * step.seq
                     + ('state', 'action', 'reward').index(name))


def write_bag(path: Path, steps: list[Step], flush_every: int = 0, **options) -> Path:
    """Write a whole bag (a collect request first, as in a run)."""
    with open_writer(path, **options) as writer:
        writer.write('/exp/collect', serialize_message(codec.encode_collect(
            CollectRequest(0, 0, -1, 4))), 0)
        for i, step in enumerate(steps):
            write_step(writer, step)
            if flush_every and i % flush_every == flush_every - 1:
                writer.flush()
    return path


def expected(steps: list[Step]) -> list[dict]:
    """Return the transitions of the steps, in store order."""
    return [row for step in steps for row in step.transitions]


def assert_transitions(found: dict[str, np.ndarray], rows: list[dict]) -> None:
    """Check all() output against the known transitions, value by value."""
    assert len(found['obs']) == len(rows)
    for key in ('slot', 'seq', 'episode', 'version'):
        assert found[key].dtype == np.int64
        assert found[key].tolist() == [r[key] for r in rows], key
    assert found['terminals'].dtype == bool
    assert found['terminals'].tolist() == [r['terminals'] for r in rows]
    for key in ('obs', 'actions', 'rewards', 'next_obs'):
        assert found[key].dtype == np.float32
        want = np.array([r[key] for r in rows], dtype=np.float32)
        assert np.array_equal(found[key], want.reshape(found[key].shape)), key


def index_of(path: Path, **options) -> TransitionIndex:
    """Open an index without issuing warnings (tests look at .problems)."""
    options.setdefault('warn', False)
    return TransitionIndex(path, **options)


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_all_returns_exactly_the_transitions_across_chunks_and_files(tmp_path, compression):
    steps = make_steps(60)
    # small chunks and files: steps straddle chunks and files
    bag = write_bag(tmp_path / 'bag', steps, compression=compression, chunk_size=700,
                    max_file_messages=50)
    assert len(list(bag.glob('*.mcap'))) == 4
    with index_of(bag) as index:
        assert index.problems == []
        rows = expected(steps)
        assert len(index) == len(rows) == 60 * 3 - 15
        assert index.steps == 60
        assert (index.obs_dim, index.act_dim) == (3, 2)
        assert_transitions(index.all(), rows)
        assert 0 < sum(r['terminals'] for r in rows) < len(rows)


def test_a_single_mcap_file_and_an_explicit_namespace(tmp_path):
    steps = make_steps(12)
    bag = write_bag(tmp_path / 'bag', steps)
    with index_of(bag / 'bag_0.mcap', namespace='/exp/') as index:
        assert index.problems == []
        assert_transitions(index.all(), expected(steps))


def test_sample_is_uniform_and_each_row_is_one_transition(tmp_path):
    steps = make_steps(25, batch=3, idle_slot_every=0)
    bag = write_bag(tmp_path / 'bag', steps, chunk_size=900)
    with index_of(bag) as index:
        n = len(index)
        assert n == 75
        batch = index.sample(75_000, np.random.default_rng(7))
        assert set(batch) == set(KEYS)
        assert batch['obs'].shape == (75_000, 3) and batch['obs'].dtype == np.float32
        assert batch['actions'].shape == (75_000, 2) and batch['actions'].dtype == np.float32
        assert batch['rewards'].shape == (75_000,) and batch['rewards'].dtype == np.float32
        assert batch['next_obs'].shape == (75_000, 3)
        assert batch['terminals'].shape == (75_000,) and batch['terminals'].dtype == bool
        # every sampled row is one transition: its fields agree with each other
        seq = batch['obs'][:, 0] % 1000
        slot = batch['obs'][:, 0] // 1000
        assert np.array_equal(batch['actions'][:, 0], -batch['obs'][:, 0])
        assert np.array_equal(batch['next_obs'], batch['obs'] + 0.5)
        assert np.array_equal(batch['rewards'], seq / 2 + slot)
        terminal = {(r['seq'], r['slot']): r['terminals'] for r in expected(steps)}
        assert batch['terminals'].tolist() == [terminal[int(q), int(s)]
                                               for q, s in zip(seq, slot)]
        counts = np.bincount((seq * 3 + slot).astype(int), minlength=n)
        chi2 = float((((counts - 1000.0) ** 2) / 1000.0).sum())
        assert counts.min() > 0 and chi2 < 120, chi2          # df 74: p(chi2 > 120) < 1e-3
        again = index.sample(75_000, np.random.default_rng(7))
        assert all(np.array_equal(batch[k], again[k]) for k in KEYS)   # seeded: reproducible
        assert index.sample(0, np.random.default_rng(0))['obs'].shape == (0, 3)


def test_refresh_on_a_bag_being_written_picks_up_exactly_the_new_transitions(tmp_path,
                                                                             monkeypatch):
    decoded: list[tuple[str, int]] = []
    index_unit = StepIndexer._index_unit

    def counting_index_unit(self, indexed, buf, unit, *args):
        decoded.append((indexed.path.name, unit.offset))
        return index_unit(self, indexed, buf, unit, *args)

    monkeypatch.setattr(StepIndexer, '_index_unit', counting_index_unit)
    steps = make_steps(40)
    bag = tmp_path / 'bag'
    # 40 messages per file: 13 1/3 steps, so steps straddle the file splits
    writer = open_writer(bag, max_file_messages=40, chunk_size=1 << 20)
    index = index_of(bag, live=True)
    refresh = index.refresh
    assert len(index) == 0 and refresh() == 0
    with pytest.raises(EmptyIndexError, match=str(bag)):
        index.sample(4, np.random.default_rng(0))
    done = 0
    partial = False
    for first, last in [(0, 5), (5, 6), (6, 14), (14, 15), (15, 31), (31, 40)]:
        for step in steps[first + partial:last]:
            write_step(writer, step)
        # the next step's state and action reach the file now, its reward only later
        partial = last < len(steps)
        if partial:
            write_step(writer, steps[last], parts=('state', 'action'))
        writer.flush()
        if partial:
            write_step(writer, steps[last], parts=('reward',))
        added = refresh()
        want = expected(steps[:last])
        assert added == len(want) - done
        done = len(want)
        assert len(index) == done
        assert_transitions(index.all(), want)
        assert refresh() == 0                       # nothing new: nothing added
    writer.close()                                  # the open file's footer and metadata
    assert refresh() == 0
    assert_transitions(index.all(), expected(steps))
    assert index.problems == []
    assert len(list(bag.glob('*.mcap'))) == 3       # steps crossed two file splits
    assert decoded and len(decoded) == len(set(decoded))   # no unit was decoded twice
    index.close()


def seqs_in_chunks(path: Path, keep: int) -> dict[str, set[int]]:
    """Per topic name, the seqs of the messages in the chunks that end by byte ``keep``.

    Read with mcap's own reader and rclpy's deserializer from the intact file.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    found: dict[str, set[int]] = {'state': set(), 'action': set(), 'reward': set()}
    with open(path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
        topics = {c.id: c.topic.rsplit('/', 1)[1] for c in summary.channels.values()}
        for chunk_index in summary.chunk_indexes:
            if chunk_index.chunk_start_offset + chunk_index.chunk_length > keep:
                continue
            stream.seek(chunk_index.chunk_start_offset + 9)
            for record in breakup_chunk(Chunk.read(ReadDataStream(stream))):
                if isinstance(record, Message) and topics[record.channel_id] in found:
                    name = topics[record.channel_id]
                    msg = deserialize_message(record.data, Float64MultiArray)
                    found[name].add(codec.DECODERS[name](msg).seq)
    return found


def test_a_truncated_open_file_contributes_only_its_complete_steps(tmp_path):
    from mcap.reader import make_reader
    steps = make_steps(30)
    source = write_bag(tmp_path / 'bag', steps, flush_every=2, chunk_size=1 << 20) / 'bag_0.mcap'
    data = source.read_bytes()
    with open(source, 'rb') as stream:
        ends = [c.chunk_start_offset + c.chunk_length
                for c in make_reader(stream).get_summary().chunk_indexes]
    assert len(ends) == 15
    summary_start = int.from_bytes(data[-8 - 20:-8 - 12], 'little')   # from the footer
    assert data[summary_start - 13] == 0x0F                           # the data end record
    cuts = set(np.random.default_rng(3).integers(100, len(data), size=12).tolist())
    cuts |= {ends[0] - 1, ends[0], ends[3] - 1, ends[3], ends[3] + 5, ends[-1] + 1,
             summary_start - 1, summary_start, len(data) - 1}
    for cut in sorted(cuts):
        bag = tmp_path / f'cut_{cut}'
        bag.mkdir()
        (bag / 'bag_0.mcap').write_bytes(data[:cut])
        found = seqs_in_chunks(source, cut)
        want = found['state'] & found['action'] & found['reward']
        assert want == set(range(len(want)))        # a gap-free prefix of the steps
        rows = [r for s in steps if s.seq in want for r in s.transitions]
        with index_of(bag, live=True) as index:     # the open file of a live bag
            assert_transitions(index.all(), rows)
            assert index.problems == []
        if not want and cut < ends[0]:
            with pytest.raises(NoTransitionTopicsError, match='truncated'):
                index_of(bag)
            continue
        with index_of(bag) as offline:              # a crashed run's file: say so
            assert_transitions(offline.all(), rows)
            what = 'truncated' if cut < summary_start else 'no valid summary/footer'
            assert any(what in p.problem for p in offline.problems), (cut, offline.problems)


def test_index_memory_is_a_few_integers_per_transition_whatever_obs_dim(tmp_path):
    sizes = {}
    for batch in (1, 4):
        for obs_dim in (3, 40):
            steps = make_steps(50, batch=batch, obs_dim=obs_dim, idle_slot_every=0)
            bag = write_bag(tmp_path / f'bag_{batch}_{obs_dim}', steps, chunk_size=1 << 22)
            with index_of(bag) as index:
                assert len(index) == 50 * batch
                assert index.index_bytes / len(index) < 64
                sizes[batch, obs_dim] = index.index_bytes
    assert sizes[1, 3] == sizes[1, 40] and sizes[4, 3] == sizes[4, 40]
    assert sizes[4, 3] / 200 < 17                   # 8 B/transition + 32 B/step (B = 4)


def test_bad_paths_raise_specific_errors_naming_the_path(tmp_path):
    missing = tmp_path / 'nope'
    with pytest.raises(BagNotFoundError, match=str(missing)) as raised:
        TransitionIndex(missing)
    assert isinstance(raised.value, StoreError)
    empty = tmp_path / 'empty'
    empty.mkdir()
    with pytest.raises(BagNotFoundError, match='not a bag'):
        TransitionIndex(empty)
    collect_only = tmp_path / 'collect_only'
    with BagWriter(collect_only) as writer:
        writer.add_topic('/exp/collect', I64, qos_profile_yaml(depth=1))
        writer.write('/exp/collect', serialize_message(codec.encode_collect(
            CollectRequest(0, 0, -1, 4))), 0)
    with pytest.raises(NoTransitionTopicsError, match='state/action/reward.*/exp/collect'):
        TransitionIndex(collect_only)
    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'garbage_0.mcap').write_bytes(b'not an mcap file at all' * 10)
    with pytest.raises(NoTransitionTopicsError, match='not an MCAP file'):
        TransitionIndex(garbage, warn=False)
    no_reward = tmp_path / 'no_reward'
    with BagWriter(no_reward) as writer:
        writer.add_topic('/exp/state', F64)
        writer.write('/exp/state', make_steps(1)[0].state, 0)
    with pytest.raises(NoTransitionTopicsError, match='no readable action/reward topic'):
        TransitionIndex(no_reward)
    (tmp_path / 'live').mkdir()
    with index_of(tmp_path / 'live', live=True) as index:   # live: no data yet is fine
        assert len(index) == 0 and index.refresh() == 0


def test_a_corrupt_chunk_is_skipped_and_reported(tmp_path):
    from mcap.reader import make_reader
    steps = make_steps(40)
    bag = write_bag(tmp_path / 'bag', steps, flush_every=4)
    path = bag / 'bag_0.mcap'
    with open(path, 'rb') as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    bad = chunks[4]
    data = bytearray(path.read_bytes())
    data[bad.chunk_start_offset + bad.chunk_length - 20] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match='corrupt chunk'):
        index = TransitionIndex(bag)
    with index:
        assert len(index.problems) == 1 and 'corrupt chunk' in index.problems[0].problem
        seqs = sorted(set(index.all()['seq'].tolist()))
        lost = set(range(40)) - set(seqs)
        assert 4 <= len(lost) <= 6                   # that chunk's steps (and a straddler)
        rows = [r for s in steps if s.seq in seqs for r in s.transitions]
        assert_transitions(index.all(), rows)
        index.sample(100, np.random.default_rng(0))


def test_messages_the_codec_refuses_are_skipped_like_a_subscriber_would(tmp_path):
    steps = make_steps(10)
    bad_reward = Float64MultiArray()
    good = deserialize_message(steps[3].reward, Float64MultiArray)
    bad_reward.layout = good.layout
    values = np.frombuffer(good.data, np.float64).copy()
    values[1 + 4] = np.nan                           # next_obs of slot 0
    bad_reward.data = values.tolist()
    wrong_width = make_steps(1, obs_dim=5, start=6)[0]
    with open_writer(tmp_path / 'bag') as writer:
        for step in steps:
            if step.seq == 3:
                step = step._replace(reward=serialize_message(bad_reward))
            if step.seq == 6:
                step = step._replace(state=wrong_width.state)
            write_step(writer, step)
    with index_of(tmp_path / 'bag') as index:
        assert set(index.all()['seq'].tolist()) == set(range(10)) - {3, 6}
        (problem,) = index.problems
        assert '2 messages or steps not indexed' in problem.problem
        assert 'next_obs' in problem.problem and 'obs_dim 5' in problem.problem


def test_files_dropped_by_the_disk_cap_leave_the_index(tmp_path):
    steps = make_steps(60)
    bag = tmp_path / 'bag'
    # 30 messages = 10 steps per file; the cap keeps only the newest closed file
    writer = open_writer(bag, max_file_messages=30, max_total_bytes=1)
    index = index_of(bag, live=True)
    for step in steps[:8]:
        write_step(writer, step)
    writer.flush()
    assert index.refresh() == len(expected(steps[:8]))
    for step in steps[8:]:
        write_step(writer, step)
    writer.close()
    assert [d.path for d in writer.dropped_files][0] == 'bag_0.mcap'
    assert sorted(p.name for p in bag.glob('*.mcap')) == ['bag_5.mcap']
    batch = index.sample(50, np.random.default_rng(1))   # bag_0 is gone but still open
    assert batch['obs'][:, 0].max() < 3000
    assert index.refresh() == len(expected(steps[50:]))
    assert [Path(p).name for p in index.dropped_files] == ['bag_0.mcap']
    assert_transitions(index.all(), expected(steps[50:]))
    assert index.problems == []
    index.sample(50, np.random.default_rng(1))
    index.close()


def test_two_namespaces_in_one_bag(tmp_path):
    steps_a, steps_b = make_steps(6), make_steps(6, start=100)
    with open_writer(tmp_path / 'bag') as writer:
        for name in ('state', 'action', 'reward'):
            writer.add_topic(f'/b/{name}', F64, qos_profile_yaml())
        for a, b in zip(steps_a, steps_b):
            write_step(writer, a)
            write_step(writer, b, ns='/b')
    with index_of(tmp_path / 'bag') as index:
        assert_transitions(index.all(), expected(steps_a))
        assert any("'/b/state' is not indexed" in p.problem for p in index.problems)
    with index_of(tmp_path / 'bag', namespace='/b') as index:
        assert_transitions(index.all(), expected(steps_b))


def test_sample_after_close_and_warnings_by_default(tmp_path):
    bag = write_bag(tmp_path / 'bag', make_steps(5))
    shutil.copy(bag / 'bag_0.mcap', tmp_path / 'bag' / 'bag_1.mcap')   # unlisted duplicate
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        index = TransitionIndex(bag)
    assert [str(w.message) for w in caught] == [str(p) for p in index.problems]
    assert [p.problem for p in index.problems] == [
        'not listed in metadata.yaml (its writer did not close it); indexed anyway']
    assert len(index) == 2 * len(expected(make_steps(5)))
    index.close()
    with pytest.raises(StoreError, match='closed'):
        index.sample(1, np.random.default_rng(0))


def test_damaged_framing_recovers_later_chunks_through_the_summary(tmp_path):
    from mcap.reader import make_reader
    steps = make_steps(40)
    bag = write_bag(tmp_path / 'bag', steps, flush_every=4)
    path = bag / 'bag_0.mcap'
    with open(path, 'rb') as stream:
        chunks = make_reader(stream).get_summary().chunk_indexes
    data = bytearray(path.read_bytes())
    data[chunks[5].chunk_start_offset] = 0x50          # not an opcode: the walk stops there
    path.write_bytes(bytes(data))
    with index_of(bag) as index:
        (problem,) = index.problems
        assert 'damaged record framing' in problem.problem
        assert 'indexed 4 later chunks found through the summary index' in problem.problem
        assert set(index.all()['seq'].tolist()) == set(range(40)) - set(range(20, 24))


def test_a_resumed_epoch_supersedes_the_steps_made_after_its_checkpoint(tmp_path):
    """Epoch 0 ran versions 0..2, epoch 1 resumed from version 1: epoch 0's 1 and 2 are void."""
    from msg_schemas.records import make_seq

    def versioned(first_seq, versions, seq_of):
        steps = make_steps(len(versions), idle_slot_every=0, start=first_seq)
        out = []
        for step, version in zip(steps, versions):
            state = codec.decode_state(deserialize_message(step.state, Float64MultiArray))
            action = codec.decode_action(deserialize_message(step.action, Float64MultiArray))
            reward = codec.decode_reward(deserialize_message(step.reward, Float64MultiArray))
            seq = seq_of(step.seq)
            out.append(Step(seq, serialize_message(codec.encode_state(state._replace(
                seq=seq, version=np.full(3, version)))), serialize_message(
                codec.encode_action(action._replace(seq=seq, version=np.full(3, version)))),
                serialize_message(codec.encode_reward(reward._replace(seq=seq))),
                [dict(r, seq=seq, version=version) for r in step.transitions]))
        return out

    old = versioned(0, [0] * 5 + [1] * 5 + [2] * 3, lambda s: s)
    new = versioned(5, [1] * 5 + [2] * 5, lambda s: make_seq(1, 0, s))
    path = tmp_path / 'bag'
    with open_writer(path) as writer:
        for step in old:
            write_step(writer, step)
        writer.write('/exp/collect', serialize_message(codec.encode_collect(
            CollectRequest(1, 1, -1, 4, epoch=1))), 10 ** 9)
        late = versioned(13, [2], lambda s: s)       # the stopped run's bridge, still stepping
        write_step(writer, late[0])
        for step in new:
            write_step(writer, step)
    with index_of(path) as index:
        assert index.superseded_steps == 8 + 1
        assert_transitions(index.all(), expected(old[:5] + new))
        ended = sum(int(np.count_nonzero(codec.decode_reward(deserialize_message(
            s.reward, Float64MultiArray)).terminated | codec.decode_reward(deserialize_message(
                s.reward, Float64MultiArray)).truncated)) for s in old[:5] + new)
        assert index.episodes_ended == ended
    # The same rule while the bag is being written: the old steps leave the live index.
    live = tmp_path / 'live'
    writer = open_writer(live)
    for step in old:
        write_step(writer, step)
    writer.flush()
    with index_of(live, live=True) as index:
        assert len(index) == len(expected(old))
        writer.write('/exp/collect', serialize_message(codec.encode_collect(
            CollectRequest(1, 1, -1, 4, epoch=1))), 10 ** 9)
        for step in new:
            write_step(writer, step)
        writer.flush()
        index.refresh()
        assert_transitions(index.all(), expected(old[:5] + new))
    writer.close()


@pytest.mark.parametrize('metadata', [b'\xff\xfe garbage', b'rosbag2_bagfile_information: 3'])
def test_an_unreadable_metadata_yaml_counts_no_messages_as_lost(tmp_path, metadata):
    # The problem is metadata.yaml's alone: the .mcap files are indexed whole, so the warning
    # must not say "(0 messages kept)" before training on all of them.
    from mixcvar_ros.store import BagReader
    steps = make_steps(6)
    bag = write_bag(tmp_path / 'bag', steps)
    (bag / 'metadata.yaml').write_bytes(metadata)
    with index_of(bag) as index:
        (problem,) = index.problems
        assert len(index) == len(expected(steps))
    with BagReader(bag, warn=False) as reader:
        problems = [str(p) for p in reader.problems]
        assert sum(1 for _ in reader) == reader.message_count >= 3 * 6
    for text in (str(problem), *problems):
        assert 'unreadable metadata.yaml' in text and 'messages kept' not in text
