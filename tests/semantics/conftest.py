"""Semantics tests run torch single-threaded: they are small, and on a shared CPU extra intra-op threads only spin."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
