"""Shared fixtures."""
import pytest
import torch


@pytest.fixture
def one_thread():
    """Run the test with one torch thread (tiny batched linear algebra is much faster so), and
    restore the previous count afterwards."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
