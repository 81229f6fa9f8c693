import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread_seeded():
    # tiny models: one thread is fastest and avoids contention on a shared machine
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)
