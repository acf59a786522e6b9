import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    # 2-core CI boxes: two intra-op threads under contention are far slower than one.
    torch.set_num_threads(1)
