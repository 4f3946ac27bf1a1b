"""Golden runs: a short training and an evaluation whose outputs are committed under
tests/golden/, so that a change that should not change results (a redesign, a refactor) is
checked against the code that made them, bit for bit at threads=1.

    python -m tests.golden            # run the jobs and compare with tests/golden/ (what the test does)
    python -m tests.golden --write    # regenerate tests/golden/ (deliberately: the results changed on purpose)

What is compared: the trained weights and the learner's Adam moments, metrics.jsonl but for its
timings, every archived episode (decoded, tensor by tensor) and results.json but for its timings
and paths. The golden files record the CPU and torch version that made them: on another CPU
(other kernels, another order of floating-point sums) the comparison allows float32 rounding.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

import torch

from tests.cli import run

GOLDEN = Path(__file__).parent / "golden" / "golden.pt"
SMALL = [
    "threads=1",
    "env.compile=false",
    "scenario.n_agents=8",
    "scenario.max_steps=16",
    "eval.episodes=2",
    "eval.plots=false",
]
TRAIN = [
    *SMALL,
    "trainer.episodes=4",
    "collector.num_envs=2",
    "trainer.updates_per_episode=5",
    "trainer.batch_size=4",
    "trainer.eval_every=2",
    "trainer.eval_episodes=2",
    "eval.validation_episodes=2",
]
#: The evaluation: the trained checkpoint on another scenario, under a lossy radio.
EVAL = [*SMALL, "scenario=leaders", "comms=lossy", "comms.loss=0.3"]
TIMINGS = {"collect_s", "update_s", "eval_s", "elapsed_s", "seconds", "train_seconds", "checkpoint"}


def cpu() -> str:
    """The CPU model (the golden figures are bit-exact on the CPU that made them)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _untimed(value):
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _episodes(run_dir: Path) -> dict:
    from flockrl.archive import iter_episodes

    found = {}
    for episode in iter_episodes(run_dir):  # in recorded order
        found[f"{len(found):03d}"] = {
            "/".join(k if isinstance(k, tuple) else (k,)): v.clone()
            for k, v in episode.items(include_nested=True, leaves_only=True)
        }
    return found


def outputs(root: Path) -> dict:
    """Run the golden jobs in ``root`` and gather what is compared."""
    train, evaluated = root / "train", root / "eval"
    run("flockrl-train", *TRAIN, f"hydra.run.dir={train}")
    run("flockrl-eval", f"checkpoint={train}", *EVAL, f"hydra.run.dir={evaluated}")
    ckpt = torch.load(train / "checkpoint.pt", weights_only=True)
    adam = ckpt["learner"]["optimizer"]["state"]
    return {
        "weights": ckpt["policy"]["state_dict"],
        "adam": {f"{p}/{k}": v for p, state in adam.items() for k, v in state.items()},
        "metrics": [_untimed(json.loads(line)) for line in (train / "metrics.jsonl").read_text().splitlines()],
        "results": {
            name: _untimed(json.loads((d / "results.json").read_text()))
            for name, d in (("train", train), ("eval", evaluated))
        },
        "episodes": {name: _episodes(d) for name, d in (("train", train), ("eval", evaluated))},
    }


def differences(got, want, path: str = "", exact: bool = True) -> list[str]:
    """Where ``got`` and ``want`` differ (``exact``: bit for bit; else within float32 rounding)."""
    if isinstance(want, dict):
        if not isinstance(got, dict) or set(got) != set(want):
            return [f"{path}: keys {sorted(got) if isinstance(got, dict) else type(got)} != {sorted(want)}"]
        return [d for k in want for d in differences(got[k], want[k], f"{path}/{k}", exact)]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{path}: {got!r} != {want!r}"]
        return [d for k, (g, w) in enumerate(zip(got, want)) for d in differences(g, w, f"{path}[{k}]", exact)]
    if isinstance(want, torch.Tensor):
        same = (
            isinstance(got, torch.Tensor)
            and got.shape == want.shape
            and got.dtype == want.dtype
            and (
                torch.equal(got, want)
                if exact or not want.is_floating_point()
                else torch.allclose(got, want, 1e-4, 1e-5)
            )
        )
        return [] if same else [f"{path}: tensors differ (max |diff| {(got.double() - want.double()).abs().max():.3g})"]
    if isinstance(want, float) and not exact:
        return (
            []
            if isinstance(got, (int, float)) and abs(got - want) <= 1e-4 * max(1.0, abs(want))
            else [f"{path}: {got} != {want}"]
        )
    return [] if got == want else [f"{path}: {got!r} != {want!r}"]


def golden() -> dict:
    return torch.load(GOLDEN, weights_only=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="regenerate tests/golden/ from this code")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        got = outputs(Path(tmp))
    if args.write:
        GOLDEN.parent.mkdir(exist_ok=True)
        torch.save({"made_on": {"cpu": cpu(), "torch": str(torch.__version__)}, **got}, GOLDEN)
        print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size:,} bytes) on {cpu()}, torch {torch.__version__}")
        return
    want = golden()
    made_on = want.pop("made_on")
    exact = made_on == {"cpu": cpu(), "torch": str(torch.__version__)}
    found = differences(got, want, exact=exact)
    print(
        "\n".join(found)
        if found
        else f"identical to tests/golden/ ({'bit for bit' if exact else 'within float32 rounding'})"
    )
    sys.exit(1 if found else 0)


if __name__ == "__main__":
    main()
