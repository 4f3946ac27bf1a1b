"""flockrl-report: a multirun directory -> a markdown and CSV table and the paper-style figure.

    flockrl-report outputs/multirun/2026-12-12_10-00-00
    flockrl-report DIR --x scenario.v_init --title "initial velocity"

Every job directory holds ``results.json`` and Hydra's ``.hydra/overrides.yaml``. The parameters
that differ between jobs are the sweep; the figure puts one of them on the x axis (``--x``, by
default the swept parameter other than policy.K with the most values), one line per controller:
the learned policy per value of the other swept parameters (GNN K = 1, 2, ...), each expert once
(jobs that share an x value evaluated the experts on the same flocks: their means are averaged).

Training seeds are a sweep axis like any other (``flockrl-train -m seed=0,1,2 policy.K=3,4``):
jobs that differ only in ``seed`` are one setting, and every cell gives the mean ± std across
the trainings, with the spread over test flocks beside it in brackets. Runs evaluated on
validation flocks as well (``eval.validation_episodes``) get a validation column.

The table is of one protocol: its first line states it as the runs' results.json record it (test
flocks, eval seed, episode length, scenario, N, R, radio, the episode length trained on); runs
that differ in anything of it but what the sweep varies are refused.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections import defaultdict
from pathlib import Path

import yaml
from matplotlib.ticker import MaxNLocator

from flockrl.app.results.plots import plt
from flockrl.app.rundir import RESULTS, read_results
from flockrl.errors import BadInput
from flockrl.files import find, writable

POLICY_KEYS = ("policy.",)
#: The training-seed axis: jobs that differ only in it are one setting, trained several times.
SEED_KEY = "seed"
# The experts keep green (global) and red (local); learned controllers never wear those.
LEARNED_COLOURS = ["tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:cyan", "tab:olive", "tab:gray"]


def load_jobs(root: Path) -> list[dict]:
    jobs = []
    for result in find(root, RESULTS):  # symbolic links followed: a folder of linked runs is a folder of runs
        overrides_file = result.parent / ".hydra" / "overrides.yaml"
        overrides = yaml.safe_load(overrides_file.read_text()) if overrides_file.is_file() else []
        params = {}
        for item in overrides or []:
            key, _, value = item.lstrip("+~").partition("=")
            params[key] = yaml.safe_load(value) if value else value
        jobs.append({"dir": result.parent, "params": params, "results": read_results(result.parent)})
    # A key one job overrides and another leaves at its default: the default the run used, read
    # from its resolved config, so that a row says K = 3 rather than nothing.
    for key in {k for j in jobs for k in j["params"]}:
        for j in jobs:
            if key not in j["params"] and (value := _resolved(j["dir"], key)) is not _MISSING:
                j["params"][key] = value
    return jobs


_MISSING = object()


def _resolved(job_dir: Path, key: str):
    config_file = job_dir / ".hydra" / "config.yaml"
    node = yaml.safe_load(config_file.read_text()) if config_file.is_file() else None
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return _MISSING
        node = node[part]
    if isinstance(node, dict) and "name" in node:  # a group left at its default option (algorithm=mappo beside it)
        return node["name"]
    return node


#: A protocol field (see :func:`protocol_fields`) may differ between jobs where one of these swept.
def _sources(field: str) -> tuple[str, ...]:
    part, _, key = field.partition(".")
    if part == "scenario":
        return (field, "scenario", f"eval.scenario.{key}") + (("eval.steps",) if key == "max_steps" else ())
    if part == "training":  # training.scenario.<key>
        return (field.removeprefix("training."), "scenario")
    if part == "comms":
        return (field, "comms")
    if field == "eval.steps":
        return (field, "scenario.max_steps", "scenario")
    if part == "validation":
        return (f"eval.validation_{key}",)
    return (field,)


def protocol_fields(results: dict) -> dict:
    """What a job's results.json says of its protocol, flat: the test scenario's parameters
    (``scenario.*``), the test flocks (``eval.*``), the radio, the scenario trained on
    (``training.scenario.*``) and the validation flocks. Empty for a results.json without it."""
    from flockrl.app.config.comparison import flatten

    fields = {f"eval.{k}": v for k, v in (results.get("eval") or {}).items()}
    for part in ("scenario", "comms"):
        fields |= flatten(results.get(part) or {}, f"{part}.")
    trained = (results.get("training") or {}).get("scenario") or {}
    validation = results.get("validation") or {}
    fields |= {f"validation.{k}": validation[k] for k in ("episodes", "seed", "steps") if k in validation}
    return fields | {f"training.scenario.{k}": v for k, v in trained.items()}


def check_one_protocol(jobs: list[dict], keys: list[str], root: Path) -> dict:
    """The protocol the jobs share (field -> value; ``None`` where the sweep varies it); refuse
    jobs that differ in anything else."""
    per_job = [protocol_fields(j["results"]) for j in jobs]
    shared = {}
    for field in dict.fromkeys(f for fields in per_job for f in fields):
        values = {json.dumps(fields.get(field), sort_keys=True) for fields in per_job}
        if len(values) == 1:
            shared[field] = per_job[0].get(field)
        elif any(k in keys for k in _sources(field)):
            shared[field] = None
        else:
            where = defaultdict(list)
            for j, fields in zip(jobs, per_job):
                where[_label(fields.get(field, "not recorded"))].append(str(j["dir"].relative_to(root)))
            said = "; ".join(
                f"{value} in {', '.join(dirs[:4])}{', ...' if len(dirs) > 4 else ''}" for value, dirs in where.items()
            )
            raise BadInput(
                f"the runs under {root} were not measured under one protocol: {field} is {said}, and the sweep does "
                f"not vary it: report them apart (one directory each), or evaluate them again under one protocol"
            )
    return shared


def describe_protocol(shared: dict) -> str:
    """The table's first line: its protocol, as the runs recorded it."""
    if not shared:
        return "Protocol: not recorded in the runs' results.json."

    def value(field: str, fmt="{}") -> str:
        v = shared.get(field)
        return "swept" if field in shared and v is None else fmt.format(v)

    parts = [
        f"test: {value('eval.episodes')} flocks of eval.seed={value('eval.seed')}, episodes of "
        f"{value('eval.steps')} steps",
        f"scenario {value('scenario.name')}, N = {value('scenario.n_agents')}, R = {value('scenario.radius')}",
        f"comms {value('comms.name')}",
    ]
    if "training.scenario.max_steps" in shared:
        parts.append(f"trained on episodes of {value('training.scenario.max_steps')} steps")
    if "validation.episodes" in shared:
        parts.append(
            f"validation: {value('validation.episodes')} flocks of eval.validation_seed={value('validation.seed')}"
        )
    return "Protocol (read from the runs' results.json): " + "; ".join(parts) + "."


def swept(jobs: list[dict]) -> list[str]:
    keys = sorted({k for j in jobs for k in j["params"]})
    return [k for k in keys if len({json.dumps(j["params"].get(k)) for j in jobs}) > 1]


def _label(value) -> str:
    return json.dumps(value) if isinstance(value, (list, dict)) else str(value)


def _order(value) -> tuple:
    """Numbers in numeric order, before anything else in label order (job dirs sort 0, 1, 10, 2)."""
    return (0, value, "") if isinstance(value, (int, float)) else (1, 0, _label(value))


def over_seeds(jobs: list[dict]) -> list[dict]:
    """Jobs that differ only in ``seed`` merged into one per setting: per controller, the mean and
    std across trainings of the mean test cost, and the spread over test flocks (the mean of the
    per-training std); the training time is the mean."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for j in jobs:
        setting = {k: v for k, v in j["params"].items() if k != SEED_KEY}
        groups[json.dumps(setting, sort_keys=True)].append(j)
    merged = []
    for setting, members in groups.items():
        controllers = {}
        for name in dict.fromkeys(c for j in members for c in j["results"]["controllers"]):
            runs = [j["results"]["controllers"][name] for j in members if name in j["results"]["controllers"]]
            means = [r["cost_mean"] for r in runs]
            mean = sum(means) / len(means)
            std = (sum((m - mean) ** 2 for m in means) / (len(means) - 1)) ** 0.5 if len(means) > 1 else 0.0
            test = sum(r["cost_std"] for r in runs) / len(runs)
            controllers[name] = {"cost_mean": mean, "cost_std": std, "test_std": test, "seeds": len(runs)}
        seconds = [j["results"]["train_seconds"] for j in members if j["results"].get("train_seconds") is not None]
        results = {"controllers": controllers, "train_seconds": sum(seconds) / len(seconds) if seconds else None}
        validated = [j["results"]["validation"]["controllers"] for j in members if j["results"].get("validation")]
        if validated:
            results["validation"] = {"controllers": {}}
            for name in dict.fromkeys(c for v in validated for c in v):
                means = [v[name]["cost_mean"] for v in validated if name in v]
                mean = sum(means) / len(means)
                std = (sum((m - mean) ** 2 for m in means) / (len(means) - 1)) ** 0.5 if len(means) > 1 else 0.0
                results["validation"]["controllers"][name] = {"cost_mean": mean, "cost_std": std}
        merged.append({"dir": members[0]["dir"], "params": json.loads(setting), "results": results})
    return merged


def _cell(r: dict) -> str:
    cell = f"{r['cost_mean']:.4g} ± {r['cost_std']:.3g}"
    return cell + f" [{r['test_std']:.3g}]" if "test_std" in r else cell


def table(jobs: list[dict], keys: list[str]) -> tuple[list[str], list[list[str]]]:
    controllers = list(dict.fromkeys(c for j in jobs for c in j["results"]["controllers"]))
    validated = list(
        dict.fromkeys(c for j in jobs for c in (j["results"].get("validation") or {}).get("controllers", {}))
    )
    header = keys + [f"{c} validation" for c in validated] + [f"{c} cost" for c in controllers] + ["train s"]
    rows = []
    for j in sorted(jobs, key=lambda j: [_order(j["params"].get(k)) for k in keys]):
        res = j["results"]["controllers"]
        val = (j["results"].get("validation") or {}).get("controllers", {})
        cells = [_label(j["params"].get(k, "")) for k in keys]
        cells += [_cell(val[c]) if c in val else "" for c in validated]
        cells += [_cell(res[c]) if c in res else "" for c in controllers]
        seconds = j["results"].get("train_seconds")
        cells.append("-" if seconds is None else f"{seconds:.0f}")
        rows.append(cells)
    return header, rows


def series(jobs: list[dict], keys: list[str], x_key: str | None):
    """The figure's data: ``(x_key, categories, lines)``, ``lines[label][x]`` = [(mean, std), ...].

    One line per GNN setting of the other swept keys, one per expert; ``categories`` names the
    x positions when the parameter is not a number (hidden=[32, 32], ...). None without any key.
    """
    numeric = [k for k in keys if all(isinstance(j["params"].get(k), (int, float)) for j in jobs)]
    if x_key is None:
        candidates = [k for k in numeric if not k.startswith(POLICY_KEYS)] or numeric or keys
        if not candidates:
            return None
        x_key = max(candidates, key=lambda k: len({_label(j["params"].get(k)) for j in jobs}))
    categories = None if x_key in numeric else list(dict.fromkeys(_label(j["params"].get(x_key)) for j in jobs))
    lines: dict[str, dict[float, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    others = [k for k in keys if k != x_key]
    for j in jobs:
        x = j["params"].get(x_key)
        x = x if categories is None else categories.index(_label(x))
        for name, r in j["results"]["controllers"].items():
            if name.endswith("_expert"):
                label = name.replace("_", " ")
            else:
                label = " ".join([name.upper()] + [f"{k.split('.')[-1]}={_label(j['params'].get(k))}" for k in others])
            lines[label][x].append((r["cost_mean"], r["cost_std"]))
    ordered = dict(sorted(lines.items(), key=lambda item: (item[0].endswith("expert"), item[0])))
    return x_key, categories, ordered


def _mean(points: list[tuple[float, float]]) -> tuple[float, float]:
    return sum(m for m, _ in points) / len(points), sum(s for _, s in points) / len(points)


def wide_table(data) -> list[str]:
    """Markdown: one row per x, one column per line of the figure (the way one reads it)."""
    x_key, categories, lines = data
    xs = sorted({x for points in lines.values() for x in points})
    md = ["| " + " | ".join([x_key, *lines]) + " |", "|" + "|".join("---" for _ in range(len(lines) + 1)) + "|"]
    for x in xs:
        cells = [categories[x] if categories else _label(x)]
        cells += ["{:.4g} ± {:.3g}".format(*_mean(points[x])) if x in points else "" for points in lines.values()]
        md.append("| " + " | ".join(cells) + " |")
    return md


def figure(data, path: Path, title: str, seeded: bool = False) -> Path:
    x_key, categories, lines = data
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    learned = iter(LEARNED_COLOURS)
    for label, points in lines.items():
        xs = sorted(points)
        means, stds = zip(*(_mean(points[x]) for x in xs))
        if "expert" in label:
            style = {"linestyle": "--", "color": "tab:green" if "global" in label else "tab:red"}
        else:
            style = {"color": next(learned, None)}
        # On a log axis a bar below zero is meaningless: the lower bar stops at a tenth of the mean.
        lower = [min(s, 0.9 * m) for m, s in zip(means, stds)]
        ax.errorbar(xs, means, yerr=[lower, stds], marker="o", capsize=3, label=label, **style)
    if categories is not None:
        ax.set_xticks(range(len(categories)), categories, rotation=20)
    elif all(float(x).is_integer() for points in lines.values() for x in points):
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # K = 1..4, not 1.5
    ylabel = "cost (mean over test episodes)" + (", ± std over training seeds" if seeded else "")
    ax.set(xlabel=x_key, ylabel=ylabel, yscale="log", title=title or f"cost against {x_key}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def report(root: Path, x_key: str | None = None, title: str = "", figure_view: bool = True) -> dict:
    if not Path(root).is_dir():
        raise BadInput(
            f"directory={str(root)!r} is not a directory: give a flockrl-train or flockrl-eval (multi)run one"
        )
    writable(Path(root) / "report.md", "directory")  # where the report goes, before any run is read
    jobs = load_jobs(root)
    if not jobs:
        raise BadInput(f"no results.json under {root}: give a flockrl-train or flockrl-eval (multi)run directory")
    keys = swept(jobs)
    shared = check_one_protocol(jobs, keys, root)
    seeds = len({j["params"].get(SEED_KEY) for j in jobs}) if SEED_KEY in keys else 1
    if seeds > 1:
        jobs, keys = over_seeds(jobs), [k for k in keys if k != SEED_KEY]
    if x_key is not None and x_key not in keys:
        raise BadInput(f"--x {x_key!r} is not a swept parameter of {root}; swept: {keys or 'none'}")
    header, rows = table(jobs, keys)
    data = series(jobs, keys, x_key) if figure_view else None
    # The figure's view first (cost by x, a column per line), then every job with its parameters.
    md = [describe_protocol(shared), ""]
    md += wide_table(data) + [""] if data and len(keys) > 1 else []
    if seeds > 1:
        md += [
            f"Over {seeds} training seeds: mean ± std across trainings of the mean test cost; in brackets, the "
            "spread over test flocks (the mean of each training's std over test episodes).",
            "",
        ]
    md += ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    (root / "report.md").write_text("\n".join(md) + "\n")
    with open(root / "report.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    fig = figure(data, root / "report.png", title, seeds > 1) if data else None
    print("\n".join(md))
    print(f"\nwrote {root / 'report.md'}, {root / 'report.csv'}" + (f", {fig}" if fig else ""))
    return {"jobs": len(jobs), "swept": keys, "seeds": seeds, "figure": fig}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="flockrl-report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("directory", type=Path, help="a Hydra multirun directory (or any directory of runs)")
    parser.add_argument("--x", dest="x_key", default=None, help="the swept parameter for the x axis")
    parser.add_argument("--title", default="", help="the figure's title")
    parser.add_argument(
        "--no-figure", action="store_true", help="only the table of every setting (a study whose rows are not a sweep)"
    )
    args = parser.parse_args(argv)
    try:
        report(args.directory, args.x_key, args.title, figure_view=not args.no_figure)
    except (FileNotFoundError, ValueError) as err:  # BadInput is a ValueError
        print(f"flockrl-report: error: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
