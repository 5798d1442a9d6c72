"""Every task can be damaged: a finite damage limit in its success rule, so success by
forcing is failure."""

import math

import pytest
from rollout import run_expert

import sim
from sim.tasks import REGISTRY, register
from sim.tasks.base import Task
from sim.tasks.usb_insertion import DAMAGE_N as USB_DAMAGE_N


@pytest.mark.parametrize("name", sorted(REGISTRY))
def test_every_registered_task_has_a_finite_damage_limit(name):
    for variant in REGISTRY[name].variants:
        limit = sim.make_env(name, variant=variant, cameras=False).task.damage_limit_n
        assert math.isfinite(limit) and 0 < limit <= 100, (name, variant, limit)


@pytest.mark.parametrize("limit", [None, math.inf, 0.0, "40"])
def test_a_task_without_a_finite_damage_limit_cannot_be_registered(limit):
    attrs = (
        {"name": "undamageable"}
        if limit is None
        else {"name": "undamageable", "damage_limit_n": limit}
    )
    with pytest.raises(TypeError, match="finite damage limit"):
        register(type("Undamageable", (Task,), attrs))
    assert "undamageable" not in REGISTRY


def test_a_forced_usb_insertion_is_a_failure():
    env = sim.make_env("usb_insertion", cameras=False)
    run_expert(env, seed=0, blind=False)
    assert env.success() and not env.failed()
    assert env.task.peak_force < USB_DAMAGE_N
    # the same state reached by pressing past the damage limit
    env.task.peak_force = USB_DAMAGE_N + 1.0
    assert not env.success()
    assert env.failed()


def test_bimanual_tasks_come_after_the_single_arm_ones():
    """Evaluation seeds depend on a task's index in sim.TASKS: the bimanual tasks must not move
    a single-arm one."""
    arms = [len(REGISTRY[name].arms) for name in sim.TASKS]
    assert sim.TASKS[:5] == (
        "button_pressing",
        "cabinet_opening",
        "object_flipping",
        "usb_insertion",
        "whiteboard_wiping",
    )
    assert arms == sorted(arms) and set(sim.TASKS[5:]) == {
        "plug_insertion",
        "drawer_opening",
        "bimanual_whiteboard_wiping",
        "plug_removal",
    }
    assert all(n == 2 for n in arms[5:])
