"""sim: a MuJoCo suite of contact-rich manipulation tasks on one simulated Franka
Panda or two (bimanual).

Public API (everything else is internal):
    TASKS                         names of the tasks
    make_env(task, variant=, seed=, cameras=) -> Env
    make_expert(task, blind=, seed=) -> Expert
    task_cameras(task) -> names    the cameras an env of the task renders: external,
                                   then each arm's wrist
    Command                       absolute TCP pose + gripper command per arm
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede `import mujoco`
# Where EGL falls back to Mesa's software rasterizer (llvmpipe: a machine without a GPU), it splits
# every frame among helper threads; for images of 32-128 px the hand-off costs more than it saves,
# and drawing in the renderer's own thread gives the same pixels in 13-40 % less CPU time
# (BENCHMARKS.md, "Simulator"). Hardware drivers ignore the variable; a value already set wins. Read
# when the first GL context is made, which is always later.
os.environ.setdefault("LP_NUM_THREADS", "0")

from sim.env import (
    CONTROL_HZ,
    IMAGE_HZ,
    CameraConfig,
    Command,
    Env,
    EnvConfig,
    make_env,
    task_cameras,
)  # noqa: E402
from sim.experts import make_expert  # noqa: E402
from sim.tasks import REGISTRY as _TASK_REGISTRY  # noqa: E402

TASKS: tuple[str, ...] = tuple(_TASK_REGISTRY)

__all__ = [
    "CONTROL_HZ",
    "IMAGE_HZ",
    "TASKS",
    "CameraConfig",
    "Command",
    "Env",
    "EnvConfig",
    "make_env",
    "make_expert",
    "task_cameras",
]
