"""The comparison's table, from the runs' own files (results.json, run.json, metrics.jsonl)."""

import json
import statistics
import sys
from pathlib import Path

root = Path(sys.argv[1] if len(sys.argv) > 1 else "outputs/rl_compare")
rows = {}
for d in sorted(root.glob("*_s*")):
    if not d.is_dir() or not (d / "results.json").is_file():
        continue
    r = json.loads((d / "results.json").read_text())
    cfg = json.loads((d / "run.json").read_text())["config"]
    m = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    algo = r["training"]["algorithm"]
    rows.setdefault(algo, []).append(
        dict(
            seed=cfg["seed"],
            gnn=r["controllers"]["gnn"]["cost_mean"],
            local=r["controllers"]["local_expert"]["cost_mean"],
            glob=r["controllers"]["global_expert"]["cost_mean"],
            train_s=r["train_seconds"],
            episodes=m[-1]["episode"],
            protocol=(r["eval"]["episodes"], r["eval"]["steps"], r["eval"]["seed"], r["scenario"]["n_agents"]),
        )
    )


def ms(xs):
    return f"{statistics.mean(xs):.1f} ± {statistics.stdev(xs):.1f}" if len(xs) > 1 else f"{xs[0]:.1f}"


print("| algorithm | seeds | episodes | gnn cost (mean ± std over seeds) | per seed | train s (mean) |")
print("|---|---|---|---|---|---|")
for algo in ("dagger", "ippo", "mappo"):
    rs = sorted(rows.get(algo, []), key=lambda x: x["seed"])
    if not rs:
        continue
    per_seed = ", ".join("%.1f" % x["gnn"] for x in rs)
    print(
        f"| {algo} | {','.join(str(x['seed']) for x in rs)} | {rs[0]['episodes']} | {ms([x['gnn'] for x in rs])} | "
        f"{per_seed} | {statistics.mean(x['train_s'] for x in rs):.0f} |"
    )
allr = [x for v in rows.values() for x in v]
print(
    "local_expert",
    sorted({round(x["local"], 2) for x in allr}),
    "global_expert",
    sorted({round(x["glob"], 2) for x in allr}),
)
print("protocols (test episodes, steps, eval.seed, N):", sorted({x["protocol"] for x in allr}))
