"""`fdl analyze <analysis> [overlays...] [key=value...]`: analyses of trained runs (trains what
is missing first)."""

from __future__ import annotations

import json

from fdl.config import compose, split_cli

ANALYSES = (
    "age-accuracy",
    "force-sensitivity",
    "learning-curves",
    "model-seeds",
    "peak-force",
    "rollout-curve",
    "target-magnitudes",
)


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "analyze",
        help="analyses of trained runs and evaluations (force-sensitivity, peak-force)",
        description="force-sensitivity: on every validation window, how far the stage-2 "
        "teacher's chunk moves when the recorded wrench history is replaced by the "
        "agnostic mode (and, as a control, by a measured zero wrench), stratified by "
        "the true contact force. Writes force_sensitivity.json into the stage-2 run. "
        "peak-force: where and why each traced trial of an `fdl eval` output "
        "directory (--eval DIR) reaches its peak contact force; writes "
        "peak_force.json there. target-magnitudes: percentiles of the "
        "translation (mm) and rotation (deg) of the extracted stage-3 targets, the "
        "figures the executor's clipping bounds are derived from. model-seeds: "
        "the evaluations of several model seeds (--eval DIR DIR ..., one `fdl eval` "
        "or `fdl study latency` output each) side by side and pooled; writes "
        "model_seeds.md/.json and plots/model_seeds.png under --out. age-accuracy: the "
        "stage-3 student's force and delay FVE by cache age, on the validation windows and on "
        "the queries of --episodes validation episodes per --latencies added latency (true "
        "corrections computed live); writes age_accuracy.json into the stage-3 run. "
        "learning-curves: each finished stage's validation loss by step, its best step and "
        "the step from which it stays within 5 % of the best (prints JSON). rollout-curve: "
        "--method's success on --trials validation seeds at every snapshot of the run it "
        "deploys (trainer.snapshot_every_steps) and at last.ckpt, and what choosing the step by "
        "rollouts buys, cross-fitted over two halves of the trials; writes "
        "rollout_curve-<method>.json into the run (prints JSON).",
    )
    parser.add_argument("analysis", choices=ANALYSES)
    parser.add_argument(
        "config",
        nargs="*",
        help="overlays (smoke, tasks/usb_insertion, baselines/forcevla, a path) "
        "and key=value overrides, applied left to right",
    )
    parser.add_argument(
        "--eval",
        dest="eval_dirs",
        nargs="+",
        default=None,
        metavar="DIR",
        help="peak-force: the output directory of an `fdl eval` run with traces (--traces N); "
        "model-seeds: one evaluation directory per model seed",
    )
    parser.add_argument("--out", default=None, help="model-seeds: where to write the comparison")
    parser.add_argument(
        "--labels",
        nargs="+",
        default=None,
        help="model-seeds: a name per --eval directory (default: the directories' names)",
    )
    parser.add_argument(
        "--dataset",
        default=None,
        help="peak-force: a demonstration dataset directory, analysed as the row 'expert'",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help=(
            "torch CPU threads for the analysis (default: torch's; 1 is often fastest on few "
            "shared cores)"
        ),
    )
    parser.add_argument(
        "--latencies",
        type=float,
        nargs="+",
        default=[0.0, 0.1, 0.2],
        help="age-accuracy: added reference latencies (s) of the deployed episodes",
    )
    parser.add_argument(
        "--episodes", type=int, default=5, help="age-accuracy: episodes per added latency"
    )
    parser.add_argument(
        "--method", default="temporal_teacher", help="rollout-curve: the method deployed"
    )
    parser.add_argument(
        "--trials", type=int, default=20, help="rollout-curve: validation trials per checkpoint"
    )
    parser.add_argument("--workers", type=int, default=1, help="rollout-curve: trial processes")
    parser.set_defaults(run=run)


def run(args) -> int:
    if args.analysis == "age-accuracy":
        return _age_accuracy(args)
    if args.analysis == "model-seeds":
        return _model_seeds(args)
    if args.analysis == "peak-force":
        return _peak_force(args)
    if args.analysis == "learning-curves":
        from fdl.analysis import learning_curves

        print(json.dumps(learning_curves.run(compose(*split_cli(args.config)))))
        return 0
    if args.analysis == "rollout-curve":
        from fdl.analysis import rollout_curve

        cfg = compose(*split_cli(args.config))
        print(json.dumps(rollout_curve.run(cfg, args.method, args.trials, args.workers)))
        return 0
    if args.analysis == "target-magnitudes":
        from fdl.analysis import target_magnitudes

        print(json.dumps(target_magnitudes.run(compose(*split_cli(args.config)))))
        return 0
    from fdl.analysis import force_sensitivity

    overlays, overrides = split_cli(args.config)
    report = force_sensitivity.run(compose(overlays, overrides), threads=args.threads)
    print(
        f"force sensitivity of {report['checkpoint']} on {report['windows']} validation windows "
        f"(episodes {report['val_episodes']}):"
    )
    print(force_sensitivity.markdown_table(report))
    print(f"written: {report['path']}")
    print(json.dumps(report))
    return 0


def _age_accuracy(args) -> int:
    from fdl.analysis import age_accuracy

    if args.episodes < 0 or any(not x >= 0 for x in args.latencies):
        raise SystemExit("fdl analyze age-accuracy: --episodes and --latencies must be >= 0")
    report = age_accuracy.run(compose(*split_cli(args.config)), args.latencies, args.episodes)
    print(age_accuracy.markdown(report))
    print(f"written: {report['path']}")
    print(json.dumps(report))
    return 0


def _peak_force(args) -> int:
    from pathlib import Path

    from fdl.analysis import peak_force
    from fdl.runs import write_json_atomic

    if args.eval_dirs is None or len(args.eval_dirs) != 1 or args.config:
        raise SystemExit(
            "fdl analyze peak-force takes --eval DIR (one fdl eval output directory) and no config"
        )
    report = peak_force.analyze(args.eval_dirs[0], args.dataset)
    path = Path(args.eval_dirs[0]) / "peak_force.json"
    write_json_atomic(path, report)
    print("peak contact force causes per method (successful / all traced trials):")
    print(peak_force.markdown_table(report))
    print(f"written: {path}")
    print(
        json.dumps(
            {m: {"all": v["all"], "success": v["success"]} for m, v in report["methods"].items()}
        )
    )
    return 0


def _model_seeds(args) -> int:
    from fdl.analysis import model_seeds

    if not args.eval_dirs or args.out is None or args.config:
        raise SystemExit(
            "fdl analyze model-seeds takes --eval DIR DIR ... (one evaluation per model seed), "
            "--out DIR and no config"
        )
    try:
        report = model_seeds.run(args.eval_dirs, args.out, args.labels)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"fdl analyze model-seeds: {err}") from err
    print(model_seeds.markdown_table(report))
    print(f"written: {args.out}/model_seeds.md, model_seeds.json, plots/model_seeds.png")
    print(
        json.dumps(
            {
                m: {"latency_s": c["latency_s"], "pooled": c["pooled"], "spread": c["spread"]}
                for m, c in report["methods"].items()
            }
        )
    )
    return 0
