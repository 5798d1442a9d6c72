"""`fdl export student RUN --onnx PATH`: the correction student of a finished stage-3 run to ONNX.
`fdl export dataset DATA_DIR --format lerobot --out DIR`: a dataset as a LeRobotDataset v3.0."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "export",
        help="write a trained network or a dataset to a format other tools read (ONNX, LeRobot)",
        description="Writes the correction student of a finished stage-3 run to ONNX (fdl export "
        "student), or a demonstration dataset as a LeRobotDataset v3.0 (fdl export dataset).",
    )
    what = parser.add_subparsers(dest="network", required=True, metavar="WHAT")
    student = what.add_parser(
        "student",
        help="the correction student of a finished stage-3 run, to ONNX",
        description="Writes the correction student of a finished stage-3 run (both passes: dF_hat "
        "and dD_hat) to an ONNX file, atomically, with its input shapes, its weights' fingerprint "
        "and the run it came from in the file's metadata (fdl.deploy.onnx_student). Evaluate with "
        "it by adding deploy.student_backend=onnx deploy.student_onnx=PATH to fdl eval. Needs the "
        "extra onnx: pip install -e '.[onnx]'.",
    )
    student.add_argument(
        "run_dir", metavar="RUN", help="a finished stage-3 run directory (runs/stage3/<name>)"
    )
    student.add_argument("--onnx", required=True, metavar="PATH", help="the ONNX file to write")
    student.add_argument(
        "--checkpoint",
        choices=["last", "best"],
        default="last",
        help="which checkpoint of the run (default last, like deploy.checkpoint)",
    )
    student.set_defaults(run=run_student)
    dataset = what.add_parser(
        "dataset",
        help="a demonstration dataset, as a LeRobotDataset v3.0",
        description="Writes an fdl dataset as a LeRobotDataset v3.0 (Parquet rows at the 100 Hz "
        "control rate, one MP4 per camera holding the latest 30 Hz frame at every row, metadata "
        "in meta/): observation.state, observation.wrench (estimated), observation.wrench_true "
        "(simulator only), observation.effort, action, the instruction as the task, fdl's episode "
        "metadata as fdl/... columns of meta/episodes (docs/training.md). Needs the extra "
        "lerobot: pip install -e '.[lerobot]'. The last output line is a JSON summary.",
    )
    dataset.add_argument("data_dir", metavar="DATA_DIR", help="an fdl dataset directory")
    dataset.add_argument("--format", required=True, choices=["lerobot"], help="the format")
    dataset.add_argument("--out", required=True, metavar="DIR", help="the directory to create")
    dataset.add_argument(
        "--vcodec",
        choices=["libsvtav1", "h264"],
        default="libsvtav1",
        help="the video codec (default libsvtav1, LeRobot's)",
    )
    dataset.set_defaults(run=run_dataset)


def run_student(args) -> int:
    from fdl.deploy.onnx_student import export_run

    metadata = export_run(args.run_dir, args.onnx, args.checkpoint)
    print(
        f"written: {args.onnx} (opset {metadata['opset']}, run {metadata['run']}, checkpoint "
        f"{metadata['checkpoint']}, max |onnxruntime - torch| {metadata['max_abs_diff']:.2g})"
    )
    for name, spec in {**metadata["inputs"], **metadata["outputs"]}.items():
        print(f"  {name}: {spec['dtype']} {spec['shape']}")
    keys = ("run", "checkpoint", "opset", "weights_sha256", "config_sha256", "max_abs_diff")
    print(json.dumps({"onnx": args.onnx, **{k: metadata[k] for k in keys}}))
    return 0


def run_dataset(args) -> int:
    from fdl.interop.lerobot_export import export_dataset

    summary = export_dataset(args.data_dir, args.out, codec=args.vcodec)
    print(
        f"written: {summary['out']} ({summary['episodes']} episodes, {summary['rows']} rows at "
        f"{summary['fps']} fps, {summary['bytes'] / 1e6:.2f} MB, {summary['seconds']} s)"
    )
    print(json.dumps(summary))
    return 0
