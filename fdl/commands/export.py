"""`fdl export student RUN --onnx PATH`: write the correction student of a finished
stage-3 run to ONNX."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "export",
        help="write a trained network to a file another runtime runs (the student to ONNX)",
        description=(
            "Writes the correction student of a finished stage-3 run (both passes: dF_hat and "
            "dD_hat) to an ONNX file, atomically, with its input shapes, its weights' fingerprint "
            "and the run it came from in the file's metadata (fdl.deploy.onnx_student). Evaluate "
            "with it by adding deploy.student_backend=onnx deploy.student_onnx=PATH to fdl eval. "
            "Needs the extra onnx: pip install -e '.[onnx]'."
        ),
    )
    parser.add_argument("network", choices=["student"], help="what to export")
    parser.add_argument(
        "run_dir", metavar="RUN", help="a finished stage-3 run directory (runs/stage3/<name>)"
    )
    parser.add_argument("--onnx", required=True, metavar="PATH", help="the ONNX file to write")
    parser.add_argument(
        "--checkpoint",
        choices=["last", "best"],
        default="last",
        help="which checkpoint of the run (default last, like deploy.checkpoint)",
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.deploy.onnx_student import export_run

    metadata = export_run(args.run_dir, args.onnx, args.checkpoint)
    print(
        f"written: {args.onnx} (opset {metadata['opset']}, run {metadata['run']}, checkpoint "
        f"{metadata['checkpoint']}, max |onnxruntime - torch| {metadata['max_abs_diff']:.2g})"
    )
    for name, spec in {**metadata["inputs"], **metadata["outputs"]}.items():
        print(f"  {name}: {spec['dtype']} {spec['shape']}")
    print(
        json.dumps(
            {
                "onnx": args.onnx,
                **{
                    k: metadata[k]
                    for k in (
                        "run",
                        "checkpoint",
                        "opset",
                        "weights_sha256",
                        "config_sha256",
                        "max_abs_diff",
                    )
                },
            }
        )
    )
    return 0
