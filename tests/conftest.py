"""Shared test set-up: the toy components' module is importable from every test and subprocess;
a fixture for modules of tiny tensor work."""

import os
import sys
from pathlib import Path

import pytest
import torch

TESTS = Path(__file__).parent
sys.path.insert(0, str(TESTS))
os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(TESTS), os.environ.get("PYTHONPATH")]))


@pytest.fixture(scope="module")
def one_thread():
    """Run a module's tiny tensor work on one thread: with batches this small, intra-op thread
    hand-offs dominate, and on a busy machine they were 10-60x slower than one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
