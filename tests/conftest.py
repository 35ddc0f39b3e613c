"""Shared test settings."""
import pytest
import torch


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    # The tests' tensors are small: threads gain nothing, and on a shared, oversubscribed machine
    # OpenMP barriers make 2 threads many times slower than 1 (docs/encoder.md, BENCHMARKS.md).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
