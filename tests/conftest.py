import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

import sim  # noqa: E402

# The modules whose results run through float kernels that differ between CPUs (torch's
# AVX2 / AVX-512 paths, BLAS, MuJoCo's solver): marked `numerics`, which CI runs a second time on
# the AVX2 kernels (make test-numerics).
NUMERICS_MODULES = frozenset(
    {
        "test_agent",
        "test_executor",
        "test_flow",
        "test_implicit_rdp",
        "test_onnx_student",
        "test_oracle",
        "test_rotations",
        "test_rtc",
        "test_rtc_trained",
        "test_sim_exactness",
        "test_stage2",
        "test_student",
        "test_ta_vla",
        "test_targets",
        "test_teacher",
        "test_wrench",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__.rsplit(".", 1)[-1] in NUMERICS_MODULES:
            item.add_marker(pytest.mark.numerics)


@pytest.fixture
def one_torch_thread():
    """One torch thread: tiny models gain nothing from threads, and shared cores make
    contention costly."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def env(request):
    """A camera-less env of the test module's TASK (default variant), shared by
    the module's tests."""
    env = sim.make_env(request.module.TASK, cameras=False)
    yield env
    env.close()
