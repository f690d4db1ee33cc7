import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    # Tiny tensors: one thread is faster, and with two it collapses when the other core is
    # busy (pytest-xdist runs two workers on two cores).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
