"""`fdl report [--check] [--json]`: RESULTS.md's tables and BENCHMARKS.md's costs, from the
committed records under results/."""

from __future__ import annotations

import difflib
import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    parser = sub.add_parser(
        "report",
        help=(
            "rebuild RESULTS.md's tables from the records under results/ (no run directory needed)"
        ),
        description=(
            "Reads every record under --results (fdl eval --record TABLE writes them; --add turns "
            "a finished evaluation into records) and rewrites the generated blocks of --out "
            "(Table II, Table III, Table IV, the latency study, Table V, the list of records) "
            "with exact intervals, paired comparisons with ForceDelta and Holm's correction; "
            "prose outside the blocks is kept; and the costs block of --benchmarks (what the "
            "tables cost, from the records' timings); and draws Fig. 4 per task and Fig. 3 per "
            "kept trace (results/fig3/) under --figures. "
            "--check writes nothing and exits 1 when either document differs from what the "
            "records give."
        ),
    )
    parser.add_argument(
        "--results", default="results", help="the records' directory (default results)"
    )
    parser.add_argument(
        "--out", default="RESULTS.md", help="the document holding the blocks (default RESULTS.md)"
    )
    parser.add_argument(
        "--benchmarks",
        default=None,
        help="the document holding the costs block (default: BENCHMARKS.md beside --out)",
    )
    parser.add_argument(
        "--figures",
        default=None,
        help="the directory of the figures drawn from the records (Fig. 4 per task, Fig. 3 per "
        "kept trace; default: "
        "figures/ beside --out); --check leaves them alone",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if --out or --benchmarks is not what the records give",
    )
    parser.add_argument(
        "--json",
        action="store_true",
        help="print the records' per-seed counts as one JSON object on the last line",
    )
    parser.add_argument(
        "--add",
        metavar="EVAL_DIR",
        default=None,
        help="first write the records of a finished evaluation (its --out directory)",
    )
    parser.add_argument(
        "--table",
        default=None,
        help="with --add: the table its cells belong to (table2, table4, latency, unseen)",
    )
    parser.add_argument(
        "--command", default=None, help="with --add: the command that made the evaluation"
    )
    parser.set_defaults(run=run)


def run(args) -> int:
    from fdl.evaluate import costs, figures, records, report, trace_record

    if (args.add is None) != (args.table is None):
        raise ValueError(
            "--add and --table go together: fdl report --add runs/eval/<dir> --table table2"
        )
    if args.add is not None:
        for path in records.write(args.add, args.table, args.results, args.command):
            print(f"recorded {path}")
    found = records.load(args.results)
    documents = [
        (Path(args.out), report.blocks(found)),
        (
            Path(args.benchmarks or Path(args.out).with_name("BENCHMARKS.md")),
            {"costs": costs.costs_block(found)},
        ),
    ]
    stale = [out for out, made in documents if not _current(out, made, args.check, len(found))]
    if not args.check:
        directory = args.figures or Path(args.out).with_name("figures")
        for path in figures.write_figures(found, directory) + figures.write_trace_figures(
            trace_record.load(args.results), directory
        ):
            print(f"drawn: {path}")
    if args.check and stale:
        print(f"run fdl report: {args.results} holds {len(found)} records")
        return 1
    if args.json:
        print(json.dumps(report.summary(found)))
    return 0


def _current(out: Path, made: dict[str, str], check: bool, n_records: int) -> bool:
    """Whether `out` holds the blocks `made`; unless `check`, rewrite it where it does not (check:
    print the difference instead)."""
    from fdl.evaluate import report

    current = out.read_text() if out.is_file() else ""
    wanted = report.render(current, made)
    if wanted == current:
        if check:
            print(f"{out} is what the {n_records} records give")
        return True
    if check:
        diff = difflib.unified_diff(
            current.splitlines(True), wanted.splitlines(True), str(out), "from the records", n=1
        )
        sys.stdout.writelines(diff)
        print(f"{out} is not what the {n_records} records give")
    else:
        out.write_text(wanted)
        print(f"written: {out} ({n_records} records)")
    return False
