"""Untrained networks of a profile with a plausible normalizer, and a short rollout of a policy
(deployment tests)."""

import torch

from fdl.config import compose

EYE6 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]


def untrained_networks(cfg, seed: int = 0):
    """(TemporalTeacher, StudentModule) of `cfg` with seeded random weights, one arm, sharing a
    hand-set normalizer (actions of millimetres, states about the usb_insertion workspace,
    wrenches of 5 N)."""
    from fdl.models.language import InstructionTokenizer
    from fdl.models.temporal_teacher import TemporalTeacher
    from fdl.stages.student import StudentModule

    torch.manual_seed(seed)
    vocab = InstructionTokenizer.from_instructions(["insert the usb plug into the port"]).vocab
    teacher = TemporalTeacher.from_config(
        cfg, vocab, n_arms=1, n_cameras=len(cfg.data.cameras)
    ).eval()
    norm = teacher.normalizer
    norm.action_mean.copy_(torch.tensor([0.0, 0.0, 0.0, *EYE6, 1.0]))
    norm.action_std.copy_(torch.tensor([0.003] * 3 + [0.01] * 6 + [0.01]))
    norm.state_mean.copy_(torch.tensor([0.5, 0.0, 0.3, *EYE6, 1.0]))
    norm.wrench_std.fill_(5.0)
    norm.fitted.fill_(True)
    return teacher, StudentModule(
        cfg, 1, cfg.model.d_model, normalizer_state=norm.state_dict()
    ).eval()


def untrained_policy(cfg, method="full", mode="agnostic", **kwargs):
    """A Policy of `method` on untrained_networks(cfg) (seeded: every process that builds it
    gets the same one)."""
    from fdl.deploy import ExecutorConfig
    from fdl.deploy.policy import Policy
    from fdl.methods import METHODS

    teacher, student = untrained_networks(cfg)
    return Policy(
        method,
        teacher,
        ExecutorConfig(**METHODS[method].executor, k_steps=cfg.student.K),
        mode,
        cfg.data.cameras,
        cfg.data.image_size,
        cfg.data.force_history_s,
        cfg.data.control_hz,
        student=student,
        **kwargs,
    )


def rollout(policy, seed=100000, time_limit_s=0.5):
    """One traced smoke-profile usb_insertion episode of `policy` in the simulator, cameras on."""
    from fdl.deploy.loop import AgentConfig, run_episode
    from sim import make_env
    from sim.recorder import RecorderConfig

    cfg = compose(["smoke"])
    env = make_env(
        cfg.task.name, cameras=True, config=RecorderConfig.with_image_size(cfg.data.image_size).env
    )
    try:
        return run_episode(
            env,
            policy,
            AgentConfig.from_run_config(cfg, time_limit_s=time_limit_s),
            seed=seed,
            trace=True,
        )
    finally:
        env.close()
