import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")
# the perception tests import their shared scene as `tests.mujoco_scene`
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


import pytest  # noqa: E402


@pytest.fixture
def one_torch_thread():
    """Small tensors: single-threaded torch avoids intra-op stalls on the shared 2-core machine (and torchrl's
    batched envs raise the thread count again when they close, so it is restored after each test)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
