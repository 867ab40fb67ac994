"""Fixtures of the NeRF tests."""

import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tiny optimisations on one thread: their batches are so small that thread
    hand-offs dominate, and a busy machine makes those very slow."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
