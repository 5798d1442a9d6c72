import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

import sim  # noqa: E402


@pytest.fixture
def one_torch_thread():
    """One torch thread: tiny models gain nothing from threads, and shared cores make contention costly."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def env(request):
    """A camera-less env of the test module's TASK (default variant), shared by the module's tests."""
    env = sim.make_env(request.module.TASK, cameras=False)
    yield env
    env.close()
