"""Shared fixtures."""
import os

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


# Property tests draw their examples deterministically by default, so that a CI run cannot fail
# on a draw that the previous run did not make; `HYPOTHESIS_PROFILE=explore pytest` draws fresh
# random examples to hunt for new failures (scripts/fuzz.py runs the long random campaign).
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
