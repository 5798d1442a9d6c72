"""`fdl deploy realtime|teacher-server [overlays...] [key=value...]`, `fdl deploy keys DIR`:
deployment on the wall clock (fdl.runtime)."""

from __future__ import annotations

import importlib.util
import json

from fdl.config import compose, split_cli
from fdl.methods import NAMES

DEFAULT_BIND = "tcp://127.0.0.1:5555"


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "deploy",
        help="deployment as on a robot: the real-time runtime and its teacher server",
        description="Runs a trained method on the wall clock (fdl.runtime): the control loop "
        "at data.control_hz, the teacher as a server in its own process, the "
        "simulator as the robot in real time (docs/realtime.md).",
    )
    modes = parser.add_subparsers(dest="mode", required=True, metavar="MODE")
    common = dict(
        nargs="*", help="overlays (smoke, tasks/usb_insertion, a path) and key=value overrides"
    )

    run = modes.add_parser(
        "realtime",
        help="run a method in real time on the simulated robot; figures and plots",
        description="Commands the simulated robot of the config's task in real time for --seconds "
        "(default realtime.seconds; null: one episode) with the method's trained "
        "runs, the teacher in its own process (or realtime.teacher_endpoint). Prints "
        "the figures (ticks, missed deadlines, tick periods, both latencies, success, "
        "peak force); writes report.json, trace.npz and plots/ into --out (default "
        "<run.root>/realtime/...). Exit status 1 when the watchdog stopped the run "
        "(missed deadlines, a lost teacher), 130 after Ctrl-C, else 0 (a robot that "
        "stopped itself, e.g. the safety reflex, is the episode's outcome).",
    )
    run.add_argument("config", **common)
    run.add_argument(
        "--seconds", type=float, default=None, help="how long to command the robot (s)"
    )
    run.add_argument(
        "--method",
        default="full",
        choices=list(NAMES),
        metavar="METHOD",
        help="the method (default full)",
    )
    run.add_argument(
        "--reference-delay-s",
        type=float,
        default=None,
        help="hold every teacher reply until this long after its query (0.19: the paper's latency; "
        "default realtime.reference_delay_s)",
    )
    run.add_argument(
        "--seed",
        type=int,
        default=None,
        help="the robot's episode seed (default: the first evaluation "
        "seed of the task, the one `fdl eval --trials 1` runs)",
    )
    run.add_argument("--out", default=None, help="output directory")
    run.add_argument("--json", action="store_true", help="end with one JSON line of the figures")
    run.set_defaults(run=realtime_command)

    server = modes.add_parser(
        "teacher-server",
        help="serve a method's teacher to real-time runs (e.g. on a GPU host)",
        description="Serves the teacher of --method for `fdl deploy realtime ... "
        "realtime.teacher_endpoint=tcp://HOST:PORT` runs of the same config, until "
        "Ctrl-C. It binds loopback unless --bind names another interface, which "
        "needs --keys (CURVE: clients pin the public key with "
        "realtime.teacher_server_key).",
    )
    server.add_argument("config", **common)
    server.add_argument(
        "--bind",
        default=DEFAULT_BIND,
        help=f"the zmq endpoint to bind (default {DEFAULT_BIND}; "
        "tcp://0.0.0.0:5555 for every interface, with --keys)",
    )
    server.add_argument(
        "--keys", default=None, help="the directory of `fdl deploy keys DIR`: serve with CURVE"
    )
    server.add_argument("--method", default="full", choices=list(NAMES), metavar="METHOD")
    server.add_argument("--reference-delay-s", type=float, default=None, help="as for realtime")
    server.add_argument(
        "--threads", type=int, default=None, help="torch threads (default realtime.teacher_threads)"
    )
    server.add_argument(
        "--device",
        default=None,
        help="where the teacher's networks run: cpu, cuda, cuda:1 "
        "(default realtime.teacher_device)",
    )
    server.set_defaults(run=teacher_server_command)

    keys = modes.add_parser(
        "keys",
        help="write the teacher server's CURVE key pair (for a non-loopback --bind)",
        description="Writes DIR/teacher-server.key (public: give it to the clients, "
        "realtime.teacher_server_key) and DIR/teacher-server.key_secret (mode 0600: "
        "keep it on the server, `fdl deploy teacher-server --keys DIR`). Refuses to "
        "replace an existing pair.",
    )
    keys.add_argument("directory")
    keys.set_defaults(run=keys_command)


def _config(args):
    if importlib.util.find_spec("zmq") is None:
        raise ValueError(
            "the real-time runtime needs pyzmq: pip install -e '.[realtime]' (make install "
            "installs it)"
        )
    overlays, overrides = split_cli(args.config)
    if args.reference_delay_s is not None:
        overrides = overrides + [f"realtime.reference_delay_s={args.reference_delay_s}"]
    return compose(overlays, overrides)


def realtime_command(args) -> int:
    from fdl.runtime.run import realtime

    if args.seconds is not None and not args.seconds > 0:
        raise ValueError(f"--seconds must be > 0, got {args.seconds}")
    report = realtime(
        _config(args), args.method, seconds=args.seconds, seed=args.seed, out=args.out
    )
    for key in (
        "ticks",
        "missed_ticks",
        "tick_period_ms_p50",
        "tick_period_ms_p99",
        "reference_latency_ms_median",
        "student_latency_ms_median",
        "reference_updates",
        "success",
        "peak_force_n",
        "stopped_by",
    ):
        print(f"{key}: {report[key]}")
    for name, path in report["files"].items():
        print(f"{name}: {path}")
    if args.json:
        print(json.dumps(report))
    return {"deadlines": 1, "teacher": 1, "interrupt": 130}.get(report["stopped_by"], 0)


def teacher_server_command(args) -> int:
    from fdl.deploy.policy import build_policy, usable_device
    from fdl.evaluate.specs import policy_spec
    from fdl.runtime.teacher_server import check_endpoint, serve

    cfg = _config(args)
    check_endpoint(args.bind, args.keys)  # before anything loads
    threads = int(cfg.realtime.teacher_threads if args.threads is None else args.threads)
    if threads < 1:
        raise ValueError(f"--threads must be >= 1, got {threads}")
    device = str(usable_device(cfg.realtime.teacher_device if args.device is None else args.device))
    spec = policy_spec(cfg, args.method)
    secured = "CURVE" if args.keys is not None else "loopback, unencrypted"
    print(
        f"serving the teacher of {args.method} on {args.bind} ({secured}), its networks on "
        f"{device} (Ctrl-C ends it)"
    )
    try:
        serve(
            lambda: build_policy(spec),
            args.bind,
            1000.0 * float(cfg.realtime.reference_delay_s),
            threads,
            device=device,
            keys=args.keys,
        )
    except KeyboardInterrupt:
        pass
    return 0


def keys_command(args) -> int:
    if importlib.util.find_spec("zmq") is None:
        raise ValueError(
            "the real-time runtime needs pyzmq: pip install -e '.[realtime]' (make install "
            "installs it)"
        )
    from fdl.runtime.endpoints import write_keys

    try:
        public, secret = write_keys(args.directory)
    except FileExistsError as err:
        raise ValueError(str(err)) from None
    print(f"public key: {public} (clients: realtime.teacher_server_key={public})")
    print(
        f"secret key: {secret} (the server: fdl deploy teacher-server ... --keys {args.directory})"
    )
    return 0
