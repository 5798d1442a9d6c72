"""RESULTS.md's generated tables, built from the committed records alone (fdl.evaluate.records).

    found = records.load("results")
    summary(found)                 -> the JSON object of `fdl report --json` (shape:
                                   docs/evaluation.md, "Records")
    blocks(found)                  -> {block name: markdown}, one per block of BLOCKS
    render(text, blocks(found))    -> RESULTS.md's text with every generated block
                                   replaced (or appended)

A block sits between `<!-- fdl report: NAME begin -->` and `<!-- fdl report: NAME end -->`;
everything outside the markers is prose that the report leaves alone. In every table a method is
compared with ForceDelta (`full`) of the same task, latency and model seed over the evaluation seeds
both ran: success by Newcombe's paired interval and McNemar's exact test, Holm-corrected over the
table's whole family (every task, latency, model seed and method); peak force over the seeds both
succeed in (Wilcoxon, Holm over its own family). Where two or more model seeds exist, a pooled row
gives the two-stage bootstrap (model seeds, then trials) of the paired difference, at 95 % and at
the Bonferroni level of the table's pooled family; a cell of one model seed says `single seed`.
"Firm" on a model seed's row: McNemar's p (raw) or its Holm adjustment (corrected) below 0.05; on a
pooled row: the 95 % or the Bonferroni interval excludes 0. Only records of one configuration are
paired (the same config digest: the same recipe, data and deployment, fdl.paper's group config); a
record whose digest differs from ForceDelta's of the same task, latency and model seed is shown with
its own rate and marked `other config`, never compared, and the same holds for the latency block's
changes from +0 ms.
"""

from __future__ import annotations

import dataclasses
import re
from collections import defaultdict

import numpy as np

from fdl.evaluate import statistics
from fdl.evaluate.metrics import TrialResult
from fdl.evaluate.records import TABLES, Record
from fdl.evaluate.tables import markdown, method_name, task_name
from fdl.methods import NAMES

REFERENCE = "full"
BLOCKS = ("records", "table2", "table3", "table4", "latency", "latency_loss", "unseen")
TITLES = {
    "table2": "Table II: success",
    "table3": "Table III: peak force and completion time (Table II's trials)",
    "table4": "Table IV: the ablation matrix",
    "latency": "Fig. 4: added reference latency",
    "latency_loss": "Fig. 4: what each method loses to added latency",
    "unseen": "Table V: unseen variants",
    "costs": "What the tables cost",
}
CONFIDENCE = 0.95
BOOTSTRAP = 2000
MARKER = re.compile(r"<!-- fdl report: (\w+) begin -->\n.*?<!-- fdl report: \1 end -->", re.DOTALL)


def _cells(found: list[Record], table: str) -> dict:
    """{(task, latency ms): {method: {model seed: record}}} of one table."""
    out: dict = defaultdict(lambda: defaultdict(dict))
    for r in found:
        if r.table == table:
            out[(r.task, r.additional_latency_ms)][r.method][r.model_seed] = r
    return out


def _per_seed(by_seed: dict[int, Record]) -> dict:
    return {
        str(seed): {
            "trials": len(r.trials),
            "successes": r.successes,
            "peak_force_n": _mean([t.peak_force_n for t in r.trials if t.success]),
            "config_sha256": r.config_sha256,
        }
        for seed, r in sorted(by_seed.items())
    }


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def summary(found: list[Record]) -> dict:
    """{"records": N, "table2": {task: {method: {"per_seed": ...}}}, "table4", "latency" (a level of
    latency ms between method and per_seed), "unseen"}; a table without records is {}."""
    out: dict = {"records": len(found)}
    for table in TABLES:
        entry: dict = {}
        for (task, latency), methods in sorted(_cells(found, table).items()):
            for method, by_seed in methods.items():
                cell = {"per_seed": _per_seed(by_seed)}
                if table == "latency":
                    entry.setdefault(task, {}).setdefault(method, {})[str(latency)] = cell
                else:
                    entry.setdefault(task, {})[method] = cell
        out[table] = entry
    return out


def _ordered(methods) -> list[str]:
    return [m for m in NAMES if m in methods]


@dataclasses.dataclass
class Comparisons:
    """The comparisons of one table with ForceDelta: success and peak force per (task, latency,
    seed, method), the pooled success difference per (task, latency, method) with two or
    more model seeds."""

    success: dict = dataclasses.field(default_factory=dict)
    force: dict = dataclasses.field(default_factory=dict)
    pooled: dict = dataclasses.field(default_factory=dict)


def _trials(records: dict[str, Record], task: str) -> list[TrialResult]:
    return [dataclasses.replace(t, task=task) for r in records.values() for t in r.trials]


def comparable(records: dict[str, Record]) -> dict[str, Record]:
    """The records of one (task, latency, model seed), {method: record}, that can be paired with
    ForceDelta's: those of its config digest (all of them when ForceDelta has no record there)."""
    if REFERENCE not in records:
        return records
    config = records[REFERENCE].config_sha256
    return {m: r for m, r in records.items() if r.config_sha256 == config}


def other_config(cells: dict, task: str, latency: int, seed: int, method: str) -> bool:
    """Whether a method's record at (task, latency, seed) is left out of the comparisons with
    ForceDelta there (comparable: another config digest than ForceDelta's)."""
    records = {m: by[seed] for m, by in cells[(task, latency)].items() if seed in by}
    return method not in comparable(records)


def compare(found: list[Record], table: str, across_tasks: bool = False) -> Comparisons:
    """Every comparison of a table with ForceDelta, corrected over the table (see the module doc);
    across_tasks: also the mean over the tasks (key task "mean"), per model seed, for the methods
    evaluated on every task. Only the records of ForceDelta's config digest are compared
    (comparable)."""
    cells, out = _cells(found, table), Comparisons()
    groups = {
        key: {
            seed: comparable({m: by[seed] for m, by in methods.items() if seed in by})
            for seed in {s for by in methods.values() for s in by}
        }
        for key, methods in cells.items()
    }
    for (task, latency), seeds in groups.items():
        for seed, records in seeds.items():
            if REFERENCE not in records or len(records) < 2:
                continue
            trials = _trials(records, task)
            for method, entry in statistics.paired_success_differences(trials, REFERENCE).items():
                out.success[(task, latency, seed, method)] = entry[task]
            for method, entry in statistics.paired_peak_force_differences(
                trials, REFERENCE
            ).items():
                out.force[(task, latency, seed, method)] = entry[task]
    if across_tasks:
        _across_tasks(groups, out)
    statistics.correct_family(list(out.success.values()), CONFIDENCE)
    statistics.correct_family([e for e in out.force.values() if e["n"]], CONFIDENCE)
    _pool(groups, out)
    return out


PLATFORMS = {1: "single-arm", 2: "bimanual"}


def mean_groups(arms: dict[str, int]) -> dict[str, list[str]]:
    """{mean row: its tasks} for tasks of {task: number of arms}: "mean" over all of them, and
    "mean <platform>" over each platform's when the tasks span both platforms and that platform has
    two or more of them (a mean over one task is the task; over every task, "mean")."""
    tasks = sorted(arms)
    if len(tasks) < 2:
        return {}
    groups = {"mean": tasks}
    by_platform = {p: [t for t in tasks if arms[t] == n] for n, p in PLATFORMS.items()}
    if all(by_platform.values()):
        groups |= {f"mean {p}": ts for p, ts in by_platform.items() if len(ts) >= 2}
    return groups


def is_mean(task: str) -> bool:
    return task == "mean" or task.startswith("mean ")


def _arms(nested: dict) -> int:
    """The number of arms of the trials of a {key: {key: Record}} of one task."""
    return next(iter(next(iter(nested.values())).values())).trials[0].n_arms


def _across_tasks(groups: dict, out: Comparisons) -> None:
    arms = {task: _arms(seeds) for (task, latency), seeds in groups.items() if latency == 0}
    for name, tasks in mean_groups(arms).items():
        for seed in sorted({s for per in groups.values() for s in per}):
            per_task = [groups[(task, 0)].get(seed, {}) for task in tasks]
            if not all(per_task):
                continue
            shared = set.intersection(*(set(records) for records in per_task))
            if REFERENCE not in shared or len(shared) < 2:
                continue
            trials = [
                t for records in per_task for t in _trials({m: records[m] for m in shared}, name)
            ]
            for method, entry in statistics.paired_success_differences(trials, REFERENCE).items():
                out.success[(name, 0, seed, method)] = entry[name]


def _pool(groups: dict, out: Comparisons) -> None:
    """Two-stage bootstrap of the paired success difference over the model seeds of each (task,
    latency, method)."""
    pooled: dict = defaultdict(dict)
    for task, latency, seed, method in out.success:
        if not is_mean(task):
            pooled[(task, latency, method)][seed] = groups[(task, latency)][seed]
    family = {k: v for k, v in pooled.items() if len(v) >= 2}
    corrected = 1.0 - (1.0 - CONFIDENCE) / max(1, len(family))
    for (task, latency, method), seeds in family.items():
        differences = [
            [_paired(records[method], records[REFERENCE])] for _, records in sorted(seeds.items())
        ]
        raw = statistics.model_seed_ci(differences, BOOTSTRAP, CONFIDENCE)
        strict = statistics.model_seed_ci(differences, BOOTSTRAP, corrected)
        out.pooled[(task, latency, method)] = {
            "estimate": raw.estimate,
            "low": raw.low,
            "high": raw.high,
            "low_corrected": strict.low,
            "high_corrected": strict.high,
            "seeds": sorted(seeds),
            "family": len(family),
        }


def _paired(ours: Record, reference: Record) -> np.ndarray:
    theirs = {t.seed: t.success for t in reference.trials}
    return np.array(
        [float(t.success) - float(theirs[t.seed]) for t in ours.trials if t.seed in theirs]
    )


def _points(x: float) -> str:
    return f"{100.0 * x:+.0f}"


def _rate(r: Record) -> str:
    ci = statistics.rate_interval(np.array([t.success for t in r.trials]), CONFIDENCE)
    return f"{100 * ci.estimate:.0f} [{100 * ci.low:.0f}, {100 * ci.high:.0f}]"


def _ends(r: Record) -> str:
    stops = sum(bool(t.safety_stop) for t in r.trials)
    damage = sum(bool(t.failed) and not t.safety_stop for t in r.trials)
    return f"{r.successes} / {stops} / {damage} / {len(r.trials) - r.successes - stops - damage}"


def _verdict(firm: bool) -> str:
    return "firm" if firm else "-"


def _success_row(
    method: str, seed: str, rate: str, ends: str, force: str, c: dict | None
) -> list[str]:
    if c is None:
        return [method_name(method), seed, rate, ends, force, "", "", "", ""]
    return [
        method_name(method),
        seed,
        rate,
        ends,
        force,
        f"{_points(c['estimate'])} [{_points(c['low'])}, {_points(c['high'])}]",
        f"{c['p']:.3f}",
        f"{c['p_holm']:.3f}",
        f"{_verdict(_raw_firm(c))} / {_verdict(c['firm_holm'])}",
    ]


def _raw_firm(c: dict) -> bool:
    """The uncorrected verdict on the same test as the corrected one: McNemar's p
    below 1 - confidence."""
    return c["p"] < 1.0 - CONFIDENCE


SUCCESS_HEADER = [
    "Method",
    "model seed",
    "success % [95 % exact]",
    "ends",
    "peak force (N)",
    "vs ForceDelta (pts) [95 % Newcombe]",
    "p (McNemar)",
    "p (Holm)",
    "firm: raw / corrected",
]


def success_block(found: list[Record], table: str, comparisons: Comparisons) -> str:
    """A table's success comparison (compare's), one markdown table per (task, latency);
    "" without records."""
    cells = _cells(found, table)
    if not cells:
        return ""
    parts = []
    for (task, latency), methods in sorted(cells.items()):
        rows = []
        for method in _ordered(methods):
            by_seed = methods[method]
            single = " (single seed)" if len(by_seed) == 1 else ""
            for seed, r in sorted(by_seed.items()):
                force = _mean([t.peak_force_n for t in r.trials if t.success])
                other = other_config(cells, task, latency, seed, method)
                rows.append(
                    _success_row(
                        method,
                        f"{seed}{single}{' (other config)' if other else ''}",
                        _rate(r),
                        _ends(r),
                        "-" if force is None else f"{force:.1f}",
                        comparisons.success.get((task, latency, seed, method)),
                    )
                )
            pooled = comparisons.pooled.get((task, latency, method))
            if pooled:
                rows.append(
                    [
                        method_name(method),
                        "+".join(map(str, pooled["seeds"])) + " (two-stage)",
                        "",
                        "",
                        "",
                        f"{_points(pooled['estimate'])} [{_points(pooled['low'])}, "
                        f"{_points(pooled['high'])}]",
                        "",
                        f"[{_points(pooled['low_corrected'])}, "
                        f"{_points(pooled['high_corrected'])}] (Bonferroni, {pooled['family']})",
                        f"{_verdict(not pooled['low'] <= 0 <= pooled['high'])} / "
                        f"{_verdict(not pooled['low_corrected'] <= 0 <= pooled['high_corrected'])}",
                    ]
                )
        heading = task_name(task) + (f", +{latency} ms" if table == "latency" else "")
        parts.append(f"{heading}:\n\n" + markdown(SUCCESS_HEADER, rows))
    arms = {task: _arms(by) for (task, _), by in cells.items()}
    for name, tasks in mean_groups(arms).items():
        means = {k: v for k, v in comparisons.success.items() if k[0] == name}
        if not means:
            continue
        seeds = {seed for _, _, seed, _ in means}
        rows = [
            _success_row(
                method,
                str(seed),
                _mean_rate(cells, method, seed, tasks),
                "",
                "",
                means.get((name, 0, seed, method)),
            )
            for method in _ordered({m for *_, m in means} | {REFERENCE})
            for seed in sorted(seeds)
            if (name, 0, seed, method) in means or method == REFERENCE
        ]
        over = "the tasks" if name == "mean" else f"the {name.removeprefix('mean ')} tasks"
        parts.append(
            f"Mean over {over} (the pairs of every task together):\n\n"
            + markdown(SUCCESS_HEADER, rows)
        )
    parts.append(_verdicts(comparisons.success))
    return "\n\n".join(parts)


def _mean_rate(cells: dict, method: str, seed: int, tasks: list[str]) -> str:
    """The pooled success of a method over `tasks` at one model seed (every task the same size:
    exact)."""
    per_task = [
        np.array([t.success for t in by[method][seed].trials])
        for (task, latency), by in sorted(cells.items())
        if latency == 0 and task in tasks and seed in by.get(method, {})
    ]
    ci = statistics.success_across_tasks(per_task, BOOTSTRAP, CONFIDENCE)
    return f"{100 * ci.estimate:.0f} [{100 * ci.low:.0f}, {100 * ci.high:.0f}]"


def _verdicts(success: dict) -> str:
    def names(firm: list) -> str:
        return (
            "; ".join(
                f"{method_name(m)} on {task_name(t) if not is_mean(t) else 'the ' + t}"
                f"{f' +{lat} ms' if lat else ''} (seed {s}, {_points(c['estimate'])} pts)"
                for (t, lat, s, m), c in firm
            )
            or "none"
        )

    firm = [(k, c) for k, c in sorted(success.items()) if c["firm_holm"]]
    raw_only = [(k, c) for k, c in sorted(success.items()) if _raw_firm(c) and not c["firm_holm"]]
    return (
        "Differences from ForceDelta that hold after Holm's correction over the table's "
        f"{len(success)} comparisons: {names(firm)}. Firm before the correction only: "
        f"{names(raw_only)}."
    )


FORCE_HEADER = [
    "Method",
    "model seed",
    "peak force (N), successes",
    "true peak (N)",
    "completion (s)",
    "vs ForceDelta (N) [95 % bootstrap]",
    "pairs (both succeed)",
    "p (Wilcoxon)",
    "p (Holm)",
]


def force_block(found: list[Record], comparisons: Comparisons) -> str:
    """Table III from Table II's records: peak force (filtered estimate), true peak and completion
    time over the successful trials, and the paired peak-force difference to ForceDelta."""
    cells = _cells(found, "table2")
    if not cells:
        return ""
    parts = []
    for (task, latency), methods in sorted(cells.items()):
        rows = []
        for method in _ordered(methods):
            for seed, r in sorted(methods[method].items()):
                ok = [t for t in r.trials if t.success]
                values = [
                    _mean([getattr(t, k) for t in ok])
                    for k in ("peak_force_n", "peak_true_force_n", "completion_s")
                ]
                other = other_config(cells, task, latency, seed, method)
                row = [method_name(method), f"{seed}{' (other config)' if other else ''}"] + [
                    "-" if v is None else f"{v:.1f}" for v in values
                ]
                c = comparisons.force.get((task, latency, seed, method))
                if c is None:
                    row += ["", "", "", ""]
                elif not c["n"]:
                    row += ["-", "0", "", ""]
                else:
                    row += [
                        f"{c['estimate']:+.1f} [{c['low']:+.1f}, {c['high']:+.1f}]",
                        str(c["n"]),
                        f"{c['p']:.3f}",
                        f"{c['p_holm']:.3f}",
                    ]
                rows.append(row)
        parts.append(f"{task_name(task)}:\n\n" + markdown(FORCE_HEADER, rows))
    return "\n\n".join(parts)


def records_block(found: list[Record]) -> str:
    """One line per evaluation behind the records: table, task, profile, split, model seed,
    config digest (its first 8 hex digits), methods, commit, code digest
    (fdl.provenance.code_digest: what a dirty checkout ran), CPU."""
    if not found:
        return "No records yet."
    groups: dict = defaultdict(list)
    for r in found:
        git = r.environment.get("git") or {}
        key = (
            r.table,
            r.task,
            r.env_variant,
            r.profile,
            r.seed_split,
            r.model_seed,
            r.config_sha256[:8],
            (git.get("commit") or "?")[:7] + ("+dirty" if git.get("dirty") else ""),
            (r.environment.get("code") or {}).get("sha256", "-")[:8],
            r.environment.get("cpu", {}).get("model", "?"),
            r.environment.get("packages", {}).get("mujoco", "?"),
        )
        groups[key].append(r)
    rows = [
        [
            table,
            task_name(task),
            variant,
            profile,
            split,
            str(seed),
            config,
            commit,
            code,
            cpu,
            mujoco,
            ", ".join(_ordered({r.method for r in rs})),
            str(len(rs[0].trials)),
        ]
        for (
            (table, task, variant, profile, split, seed, config, commit, code, cpu, mujoco),
            rs,
        ) in sorted(groups.items())
    ]
    return markdown(
        [
            "table",
            "task",
            "variant",
            "profile",
            "seed split",
            "model seed",
            "config",
            "commit",
            "code",
            "CPU",
            "MuJoCo",
            "methods",
            "trials per method",
        ],
        rows,
    )


LOSS_HEADER = [
    "Method",
    "model seed",
    "success % by added latency",
    "change at",
    "pts [95 % Newcombe]",
    "p (McNemar)",
    "p (Holm)",
    "firm: raw / corrected",
]


def _loss_order(key: tuple[str, str, int]) -> tuple:
    task, method, seed = key
    return task, NAMES.index(method), seed  # records hold methods of the table only


def latency_loss_block(found: list[Record]) -> str:
    """What each method loses to added latency: per (task, method, model seed) its success at every
    latency and, at each added one, the paired change from +0 ms over the same seeds (Newcombe,
    McNemar, Holm over every change of the block); "" without latency records at +0 ms."""
    runs: dict = defaultdict(dict)
    for r in found:
        if r.table == "latency":
            runs[(r.task, r.method, r.model_seed)][r.additional_latency_ms] = r
    changes = {}
    for key, by_ms in runs.items():
        if 0 in by_ms:  # a change from +0 ms only within its configuration
            by_ms = {ms: r for ms, r in by_ms.items() if r.config_sha256 == by_ms[0].config_sha256}
            runs[key] = by_ms
        if 0 not in by_ms or len(by_ms) < 2:
            continue
        task, method, seed = key
        trials = [
            dataclasses.replace(t, method=str(ms)) for ms, r in by_ms.items() for t in r.trials
        ]
        for ms, entry in statistics.paired_success_differences(trials, "0").items():
            changes[(task, method, seed, int(ms))] = entry[task]
    if not changes:
        return ""
    statistics.correct_family(list(changes.values()), CONFIDENCE)
    rows = []
    for task, method, seed in sorted({k[:3] for k in changes}, key=_loss_order):
        by_ms = runs[(task, method, seed)]
        rates = " / ".join(
            f"{100 * by_ms[ms].successes / len(by_ms[ms].trials):.0f}" for ms in sorted(by_ms)
        )
        for ms in sorted(m for m in by_ms if m):
            c = changes[(task, method, seed, ms)]
            rows.append(
                [
                    f"{method_name(method)} ({task_name(task)})",
                    str(seed),
                    rates,
                    f"+{ms} ms",
                    f"{_points(c['estimate'])} [{_points(c['low'])}, {_points(c['high'])}]",
                    f"{c['p']:.3f}",
                    f"{c['p_holm']:.3f}",
                    f"{_verdict(_raw_firm(c))} / {_verdict(c['firm_holm'])}",
                ]
            )
    grid = sorted({ms for by_ms in runs.values() for ms in by_ms})
    return (
        f"Success at +{' / +'.join(map(str, grid))} ms and the change from +0 ms:\n\n"
        + markdown(LOSS_HEADER, rows)
    )


def blocks(found: list[Record]) -> dict[str, str]:
    """Every generated block's markdown ("No records yet." for a table without records)."""
    # Table III reads the same comparisons' peak forces
    table2 = compare(found, "table2", across_tasks=True)
    made = {
        "records": records_block(found),
        "table2": success_block(found, "table2", table2),
        "table3": force_block(found, table2),
        **{t: success_block(found, t, compare(found, t)) for t in ("table4", "latency", "unseen")},
        "latency_loss": latency_loss_block(found),
    }
    return {name: made[name] or "No records yet." for name in BLOCKS}


def _block(name: str, text: str) -> str:
    return f"<!-- fdl report: {name} begin -->\n{text}\n<!-- fdl report: {name} end -->"


def render(text: str, made: dict[str, str]) -> str:
    """`text` with each block's markers enclosing its new markdown; a block without markers in
    `text` is appended under a heading of its own."""
    present = set(MARKER.findall(text))
    out = MARKER.sub(
        lambda m: _block(m.group(1), made[m.group(1)]) if m.group(1) in made else m.group(0), text
    )
    for name in made:
        if name not in present:
            out = (
                out.rstrip("\n")
                + f"\n\n## {TITLES.get(name, 'Records')}\n\n{_block(name, made[name])}\n"
            )
    return out
