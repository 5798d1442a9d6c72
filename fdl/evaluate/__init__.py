"""Evaluation in the simulator (paper Sec. IV): paired trials -> metrics, intervals,
tables, plots, records.

    report = evaluate(cfg, ["full", "temporal_teacher"], trials=20, workers=2)
        # fdl.evaluate.pipeline

Modules: pipeline (evaluate: ensure, run, write; its doc lists the outputs), rollouts (episodes in
spawned workers, seeds), ray_backend (the same episodes as Ray tasks), journal (trials kept as they
end; resumption), metrics (per-trial rows, success / peak force / completion time / the wrench-input
audit), proportions and statistics (exact intervals, paired comparisons, Holm; bootstraps), tables
(markdown in the paper's layouts), plots, age_report (deployed against trained cache ages), specs
(method -> checkpoints), records and report (the committed records and the
RESULTS.md built from them).
"""

from fdl.evaluate.pipeline import (
    LATENCY_METHODS,
    check_tasks,
    contact_summary,
    ensure_methods,
    evaluate,
    evaluate_success,
    headline,
    input_audit,
    latency_curves,
    plan_evaluation,
    print_report,
    task_config,
    trained,
    write_evaluation,
    write_trials,
)
from fdl.evaluate.rollouts import eval_seeds, run_trials

__all__ = [
    "LATENCY_METHODS",
    "check_tasks",
    "contact_summary",
    "ensure_methods",
    "eval_seeds",
    "evaluate",
    "evaluate_success",
    "headline",
    "input_audit",
    "latency_curves",
    "plan_evaluation",
    "print_report",
    "run_trials",
    "task_config",
    "trained",
    "write_evaluation",
    "write_trials",
]
