"""flockrl-report over training seeds: one row per setting, mean ± std across trainings."""

import json

from tests.cli import run


def write_job(root, job, overrides, costs):
    (root / str(job) / ".hydra").mkdir(parents=True)
    (root / str(job) / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    controllers = {name: {"cost_mean": mean, "cost_std": std} for name, (mean, std) in costs.items()}
    results = {"controllers": controllers, "train_seconds": 10.0 * (job + 1)}
    (root / str(job) / "results.json").write_text(json.dumps(results))


def test_training_seeds_are_aggregated(tmp_path):
    job = 0
    for k in (3, 4):
        for seed, gnn in zip((0, 1, 2), (10.0, 12.0, 14.0)):
            write_job(
                tmp_path, job, [f"policy.K={k}", f"seed={seed}"], {"gnn": (gnn + k, 3.0), "global_expert": (5.0, 1.0)}
            )
            job += 1
    run("flockrl-report", str(tmp_path))
    lines = (tmp_path / "report.md").read_text().splitlines()
    assert lines[0] == "Protocol: not recorded in the runs' results.json."
    assert lines[2].startswith("Over 3 training seeds")
    rows = [line for line in lines if line.startswith("| 3") or line.startswith("| 4")]
    # K = 3: gnn 13, 15, 17 -> mean 15, std 2; test spread 3; the expert the same every time.
    assert rows[0] == "| 3 | 15 ± 2 [3] | 5 ± 0 [1] | 20 |"
    assert rows[1] == "| 4 | 16 ± 2 [3] | 5 ± 0 [1] | 50 |"
    csv = (tmp_path / "report.csv").read_text().splitlines()
    assert csv[0] == "policy.K,gnn cost,global_expert cost,train s" and len(csv) == 3


def test_a_group_left_at_its_default_option_is_named_by_that_option(tmp_path):
    """A job that chose ``algorithm=mappo`` beside one left at the default: the row says ippo, not the group's dict."""
    from flockrl.app.results.report import load_jobs, swept

    for job, (override, name) in enumerate([(["algorithm=mappo"], "mappo"), ([], "ippo")]):
        d = tmp_path / str(job)
        (d / ".hydra").mkdir(parents=True)
        (d / ".hydra" / "overrides.yaml").write_text(json.dumps(override))
        (d / ".hydra" / "config.yaml").write_text(json.dumps({"algorithm": {"name": name, "epochs": 4}}))
        (d / "results.json").write_text("{}")
    jobs = load_jobs(tmp_path)
    assert swept(jobs) == ["algorithm"]
    assert sorted(j["params"]["algorithm"] for j in jobs) == ["ippo", "mappo"]
