"""Fixtures of the core tests."""

import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """Run on one torch thread (as the nodes do): small nets stall on busy cores otherwise."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
