"""Shared by tests/ and contract_tests/: every test runs on one torch thread with a fixed seed.

The models under test are tiny; one thread is as fast as several on a quiet machine and
far faster on a shared one (thread contention), and results do not depend on the core count.
"""

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread_seeded():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)
