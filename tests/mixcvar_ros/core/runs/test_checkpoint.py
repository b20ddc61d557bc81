"""Safetensors checkpoints: round trip, and clear refusals that leave the module untouched."""

import json

import pytest
import torch
from safetensors.torch import save as save_raw

from mixcvar_ros.core.runs.checkpoint import (load_checkpoint, load_into, read_info,
                                              save_checkpoint, to_bytes)
from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.models.networks import GaussianActor
from mixcvar_ros.core.models.policies import GaussianMixturePolicy


def test_round_trip_carries_component_version_and_architecture(tmp_path):
    source = GaussianMixturePolicy(4, 2, (16, 16), [-3, -3], [3, 3])
    target = GaussianMixturePolicy(4, 2, (16, 16), [-3, -3], [3, 3])
    path = save_checkpoint(tmp_path / 'ck' / 'mix.safetensors', source, 'pi_adj_w', 7,
                           skip=('neutral.',))
    assert not list(tmp_path.glob('ck/*.tmp'))
    info = load_checkpoint(path, target, 'pi_adj_w', skip=('neutral.',))
    assert info.version == 7 and info.architecture['class'] == 'GaussianMixturePolicy'
    obs = torch.randn(5, 4)
    with torch.no_grad():
        assert torch.equal(source.adjustable(obs)[0], target.adjustable(obs)[0])
    # The neutral part was skipped, so it still differs.
    assert not torch.equal(source.neutral.log_std, target.neutral.log_std) or not torch.equal(
        source.neutral.net[0].weight, target.neutral.net[0].weight)


def test_architecture_mismatch_is_refused_and_module_untouched():
    blob = to_bytes(GaussianActor(4, 2, (16, 16)), 'pi_neutral', 1)
    other = GaussianActor(4, 2, (32, 32))
    before = {k: v.clone() for k, v in other.state_dict().items()}
    with pytest.raises(CheckpointError, match='architecture'):
        load_into(other, blob, 'pi_neutral')
    assert all(torch.equal(before[k], v) for k, v in other.state_dict().items())


def test_wrong_component_shape_and_garbage_are_refused():
    actor = GaussianActor(4, 2, (16,))
    blob = to_bytes(actor, 'pi_neutral', 1)
    with pytest.raises(CheckpointError, match="component 'pi_neutral', expected 'pi_adj_w'"):
        load_into(actor, blob, 'pi_adj_w')
    with pytest.raises(CheckpointError, match='safetensors'):
        load_into(actor, b'\x00garbage-bytes', 'pi_neutral')
    # A blob that claims the right architecture but has a mis-shaped tensor.
    _, tensors = read_info(blob)
    tensors['log_std'] = torch.zeros(3)
    meta = {'format': 'mixcvar_ros/1', 'component': 'pi_neutral', 'version': '1',
            'architecture': json.dumps(actor.architecture(), sort_keys=True)}
    with pytest.raises(CheckpointError, match="'log_std' is \\(3,\\)"):
        load_into(actor, save_raw(tensors, metadata=meta), 'pi_neutral')
    tensors['log_std'] = torch.full((2,), float('nan'))
    with pytest.raises(CheckpointError, match='NaN'):
        load_into(actor, save_raw(tensors, metadata=meta), 'pi_neutral')
    with pytest.raises(CheckpointError, match='format'):
        load_into(actor, save_raw({'x': torch.zeros(1)}), 'pi_neutral')


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(CheckpointError, match='nothere.safetensors'):
        load_checkpoint(tmp_path / 'nothere.safetensors', GaussianActor(2, 1), 'pi_neutral')


def test_blob_is_the_file_safetensors_torch_writes():
    actor = GaussianActor(4, 2, (16, 16))
    blob = to_bytes(actor, 'pi_neutral', 3)
    reference = save_raw({k: v.contiguous() for k, v in actor.state_dict().items()},
                         metadata={'format': 'mixcvar_ros/1'})

    def header_and_data(data):
        size = int.from_bytes(data[:8], 'little')
        header = json.loads(data[8:8 + size])
        header.pop('__metadata__')
        return header, data[8 + size:]

    assert header_and_data(blob) == header_and_data(reference)
    info, tensors = read_info(blob)
    assert info.version == 3
    assert all(torch.equal(tensors[k], v) for k, v in actor.state_dict().items())


def test_loading_writes_into_the_parameters_in_place():
    source, target = GaussianActor(4, 2, (16,)), GaussianActor(4, 2, (16,))
    params = {name: p for name, p in target.named_parameters()}
    load_into(target, to_bytes(source, 'pi_neutral', 1), 'pi_neutral')
    for name, p in target.named_parameters():
        assert p is params[name] and p.requires_grad
        assert torch.equal(p, source.state_dict()[name])


def test_the_activation_is_part_of_the_architecture(tmp_path):
    """A ReLU net keeps the older layout; a Tanh net is a different architecture."""
    from mixcvar_ros.core.models.networks import CategoricalActor
    relu, tanh = CategoricalActor(5, 5, (32, 32)), CategoricalActor(5, 5, (32, 32), 'tanh')
    assert 'activation' not in relu.architecture()
    assert tanh.architecture()['activation'] == 'tanh'
    assert isinstance(tanh.net[1], torch.nn.Tanh) and isinstance(relu.net[1], torch.nn.ReLU)
    assert [n for n, _ in relu.named_parameters()] == [n for n, _ in tanh.named_parameters()]
    path = save_checkpoint(tmp_path / 'tanh.safetensors', tanh, 'pi_neutral', 1)
    with pytest.raises(CheckpointError, match='architecture mismatch'):
        load_checkpoint(path, relu, 'pi_neutral')
    load_checkpoint(path, CategoricalActor(5, 5, (32, 32), 'tanh'), 'pi_neutral')
    with pytest.raises(ValueError, match='activation must be one of'):
        CategoricalActor(5, 5, (8,), 'gelu')
