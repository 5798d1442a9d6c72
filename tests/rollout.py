"""A task's scripted expert run in an env until success, failure or the time limit (task tests)."""

import sim


def run_expert(env, seed: int, blind: bool):
    """Reset `env` to `seed` and let its task's expert act until the episode ends;
    returns the expert."""
    obs = env.reset(seed=seed)
    expert = sim.make_expert(env.task.name, blind=blind, seed=seed)
    expert.reset(obs)
    while not (env.timed_out() or env.success() or env.failed()):
        obs = env.step(expert.act(obs))
    return expert


def expert_wins(env, seeds) -> int:
    """How many of `seeds` the sighted expert of `env`'s task succeeds on."""
    wins = 0
    for seed in seeds:
        run_expert(env, seed, blind=False)
        wins += env.success()
    return wins
