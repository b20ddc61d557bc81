"""Run directories as archives: whole round trips, and nothing torn or escaping unpacked."""

import io
import tarfile

import pytest
import zstandard

from mixcvar_ros.experiments.archive import ArchiveError, pack_run, unpack_run


def make_run(root):
    run = root / 'mix-seed0'
    (run / 'checkpoints' / 'run' / 'u00000005').mkdir(parents=True)
    (run / 'checkpoints' / 'run' / 'u00000005' / 'learner.safetensors').write_bytes(
        bytes(range(256)) * 40)
    (run / 'metrics.csv').write_text('update,episodes\n1,10\n')
    (run / 'bag').mkdir()
    (run / 'bag' / 'run_0.mcap').write_bytes(b'\x89MCAP0\r\n' + b'x' * 5000)
    return run


def files(run):
    return {str(p.relative_to(run)): p.read_bytes() for p in run.rglob('*') if p.is_file()}


def test_a_round_trip_gives_the_same_files_and_the_bag_only_if_asked(tmp_path):
    run = make_run(tmp_path)
    whole = pack_run(run, include_bag=True)
    info = unpack_run(whole, tmp_path / 'back' / 'mix-seed0')
    assert files(tmp_path / 'back' / 'mix-seed0') == files(run)
    assert info.files == 3 and info.archive_bytes == len(whole)
    assert info.bytes == sum(len(v) for v in files(run).values())
    unpack_run(pack_run(run, include_bag=False), tmp_path / 'back' / 'mix-seed0')  # replaces
    assert set(files(tmp_path / 'back' / 'mix-seed0')) == {
        'metrics.csv', 'checkpoints/run/u00000005/learner.safetensors'}
    assert sorted(p.name for p in (tmp_path / 'back').iterdir()) == ['mix-seed0']  # no debris


def test_a_torn_or_altered_archive_changes_nothing(tmp_path):
    run = make_run(tmp_path)
    dest = tmp_path / 'back' / 'mix-seed0'
    unpack_run(pack_run(run, include_bag=False), dest)
    before = files(dest)
    whole = pack_run(run, include_bag=True)
    with pytest.raises(ArchiveError, match='not a zstd archive'):
        unpack_run(whole[:len(whole) // 2], dest)
    raw = zstandard.ZstdDecompressor().decompressobj().decompress(whole)
    altered = raw.replace(b'1,10', b'1,99')                    # a file, not its manifest
    with pytest.raises(ArchiveError, match='metrics.csv differs from the manifest'):
        unpack_run(zstandard.ZstdCompressor().compress(altered), dest)
    assert files(dest) == before
    assert sorted(p.name for p in (tmp_path / 'back').iterdir()) == ['mix-seed0']


def test_members_outside_the_run_directory_are_refused(tmp_path):
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode='w') as tar:
        data = b'{}'
        info = tarfile.TarInfo('../outside.txt')
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    with pytest.raises(ArchiveError, match='cannot unpack'):
        unpack_run(zstandard.ZstdCompressor().compress(raw.getvalue()), tmp_path / 'r' / 'x')
    assert not (tmp_path / 'r' / 'outside.txt').exists()
    assert not (tmp_path / 'outside.txt').exists()
