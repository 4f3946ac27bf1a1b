"""Whether a run compiles an env's transition: where the steps it saves pay for the compile.

With ``env.compile=true`` the plan decides for each env a run builds (the training flocks, the
quick evaluations', the final test's), once, when the run builds it:

    compile  iff  steps x (eager - compiled) > compile

* ``steps``: the transitions the env makes in the whole run (its callers say the flock-steps they
  run; one transition steps all B flocks);
* ``eager``: the eager step, measured on this env as the run builds it (the median of the last 9
  of 10 steps of a throwaway reset: :meth:`~flockrl.sim.env.FlockingEnv.step_seconds`);
* ``compiled``: the compiled step of this graph at this thread count on this machine, from its
  :class:`MachineRecord`; without one, ``eager`` times the machine's compiled share (the median
  compiled / eager ratio of its records), or :data:`COMPILED_SHARE`;
* ``compile``: what compiling costs, recorded: a graph compiled before on this machine, whose
  inductor cache is still there, costs its cache hit (inductor's FX graph cache and AOT caches
  skip the code generation: :data:`CACHE_HIT_SHARE` of a fresh compile where none was recorded
  yet); another, a fresh compile (the machine's median, or :data:`FRESH_COMPILE_S`).

A compiled env is timed again at once (its first compiled step compiles), and what that shows
goes into the machine's record: the next run decides from measured figures. The decision, with
its figures and why, is printed and kept in the run's manifest (``run.json``, under
:data:`~flockrl.app.rundir.COMPILE_PLAN`, by env): compiled and eager transitions round
differently, so a continued run takes the decision from there instead of measuring again, and
stays the uninterrupted run, bit for bit. ``env.compile=false`` never compiles.
``benchmarks/bench_compile.py`` measures the figures the defaults come from.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import statistics
import sys
import tempfile
from pathlib import Path

import torch

from flockrl.app import rundir
from flockrl.app.config.schema_cache import cache_root
from flockrl.sim.env import FlockingEnv

#: A fresh compile of one env shape where this machine recorded none (seconds):
#: ``benchmarks/bench_compile.py`` measured 9.9-18.7 s on 2 shared AMD EPYC cores (load 1.3-4.7).
FRESH_COMPILE_S = 15.0
#: A cache hit's share of a fresh compile where none was recorded: 0.12-0.21 there, 0.32 in a
#: training run beside other jobs (3.1 s against 9.6).
CACHE_HIT_SHARE = 0.25
#: The compiled step's share of the eager one where this machine recorded none: 0.40-0.44 there at
#: B = 4 and 8, 0.18 at B = 20 (N = 100, K = 3, one thread): the cautious end.
COMPILED_SHARE = 0.45
#: Eager steps timed for the decision; the first (its allocations) is left out.
PROBE_STEPS = 10
RECORD_FORMAT = 1


def pays(steps: int, eager_s: float, compiled_s: float, compile_s: float) -> bool:
    """Whether compiling pays: ``steps`` transitions save ``eager_s - compiled_s`` each, and the sum
    exceeds ``compile_s``.

    Examples:
        >>> pays(50_000, eager_s=1.4e-3, compiled_s=0.6e-3, compile_s=15.0)  # 40 s saved
        True
        >>> pays(3_000, eager_s=1.4e-3, compiled_s=0.6e-3, compile_s=15.0)  # 2.4 s
        False
        >>> pays(3_000, eager_s=1.4e-3, compiled_s=0.6e-3, compile_s=1.5)  # the same, from the cache
        True
    """
    return steps * (eager_s - compiled_s) > compile_s


def cpu_model() -> str:
    """This machine's CPU, as /proc/cpuinfo names it (elsewhere: the platform's name for it)."""
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    return line.partition(":")[2].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def inductor_cache() -> list:
    """Inductor's cache directory and its inode (a directory removed and made again is another
    one: what it held is gone); None for the inode where it does not exist."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    path = cache_dir()
    try:
        return [path, os.stat(path).st_ino]
    except OSError:
        return [path, None]


class MachineRecord:
    """What compiling cost and gave on this machine, by graph: one JSON file in flockrl's cache
    directory (``$FLOCKRL_CACHE_DIR``, else ``$XDG_CACHE_HOME/flockrl`` or ``~/.cache/flockrl``).

    An entry is keyed by what the graph is made from (``FlockingEnv.graph_key``: the scenario and
    its config, B, N, K, the radio, the message dtype, ...), torch's version and the CPU model, and
    holds the fresh and cache-hit compile times, the inductor cache the graph went into and, by
    thread count, the eager and compiled steps. A damaged file is ignored with a warning (and
    written anew); one that cannot be written costs only the record.

    Args:
        path (Path, optional): the file. Defaults to ``None``: ``compiles.json`` in the cache directory.

    Examples:
        >>> import tempfile
        >>> record = MachineRecord(Path(tempfile.mkdtemp()) / "compiles.json")
        >>> record.note("abc", "B=8 N=100 K=3", compile_s=12.0, fresh=True, threads=1, eager_s=1e-3, compiled_s=4e-4)
        >>> record.entry("abc")["fresh_compile_s"], record.compiled_share()
        (12.0, 0.4)
    """

    def __init__(self, path: Path | None = None):
        self.path = Path(path) if path is not None else cache_root() / "compiles.json"

    def _read(self) -> dict:
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return {}
        except OSError as error:
            return self._ignored(error.strerror or str(error))
        try:
            data = json.loads(text)
            entries = data["entries"] if data.get("format") == RECORD_FORMAT else {}
            if not isinstance(entries, dict) or not all(isinstance(e, dict) for e in entries.values()):
                raise ValueError("its entries are not JSON objects")
        except (ValueError, KeyError, AttributeError, TypeError) as error:
            return self._ignored(str(error) or type(error).__name__)
        return entries

    def _ignored(self, why: str) -> dict:
        print(f"flockrl: warning: {self.path} is damaged ({why}): ignored, written anew", file=sys.stderr)
        return {}

    def entry(self, key: str) -> dict | None:
        """The record of the graph ``key`` (see :func:`graph_digest`), None if it was never compiled here."""
        return self._read().get(key)

    def compiled_share(self) -> float | None:
        """The median compiled / eager step of every graph and thread count recorded (None: none)."""
        shares = [
            steps["compiled_s"] / steps["eager_s"]
            for entry in self._read().values()
            for steps in entry.get("steps", {}).values()
            if steps.get("eager_s") and steps.get("compiled_s")
        ]
        return statistics.median(shares) if shares else None

    def fresh_compile_s(self) -> float | None:
        """The median fresh compile recorded (None: none)."""
        times = [e["fresh_compile_s"] for e in self._read().values() if e.get("fresh_compile_s")]
        return statistics.median(times) if times else None

    def note(
        self, key: str, shape: str, *, compile_s: float, fresh: bool, threads: int, eager_s: float, compiled_s: float
    ) -> None:
        """Record one measured compile of graph ``key`` (``shape`` says which it is, for a reader):
        fresh or a cache hit, and the steps it gave at ``threads`` threads."""
        entries = self._read()
        entry = entries.setdefault(key, {})
        entry["shape"] = shape
        entry["fresh_compile_s" if fresh else "cached_compile_s"] = compile_s
        entry["inductor_cache"] = inductor_cache()
        entry.setdefault("steps", {})[str(threads)] = {"eager_s": eager_s, "compiled_s": compiled_s}
        data = json.dumps({"format": RECORD_FORMAT, "entries": entries}, indent=1, sort_keys=True)
        try:  # a file of this process's own, renamed into place: jobs side by side never mix their writes
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile("w", dir=self.path.parent, prefix=".compiles-", delete=False) as file:
                file.write(data)
            os.replace(file.name, self.path)
        except OSError as error:
            print(f"flockrl: warning: cannot write {self.path} ({error.strerror or error})", file=sys.stderr)


def graph_digest(env: FlockingEnv) -> str:
    """The key of ``env``'s compiled graph on this machine: its graph, torch's version, the CPU."""
    key = json.dumps([env.graph_key(), torch.__version__, cpu_model()])
    return hashlib.sha256(key.encode()).hexdigest()[:16]


class CompilePlan:
    """The compile decisions of one run in ``out`` (see the module docstring); ``enabled``:
    ``env.compile``. Picklable: remote collector workers take the decisions made here.

    Args:
        enabled (bool): whether compiling may pay (``env.compile``); False never compiles.
        out (Path, optional): the run directory, whose manifest keeps the decisions. Defaults to
            ``None``: kept in this object only.
        record (MachineRecord, optional): this machine's record. Defaults to ``None``: the cache
            directory's.

    Examples:
        >>> import tempfile
        >>> plan = CompilePlan(True, record=MachineRecord(Path(tempfile.mkdtemp()) / "compiles.json"))
        >>> env = FlockingEnv(num_envs=2, n_agents=10, seed=0)
        >>> env = plan.apply(env, "training", flock_steps=400)  # doctest: +ELLIPSIS
        flockrl: compile plan, training env (B=2 N=10 K=3): eager: 200 steps x ...
        >>> plan.decisions["training"]["compile"]  # 200 steps never pay for a compile
        False
    """

    def __init__(self, enabled: bool, out: Path | None = None, record: MachineRecord | None = None):
        self.enabled, self.out, self.record = enabled, out, record
        self._decisions: dict | None = None
        self.members, self.outs = 1, [out]  # a stacked group's: its size and every member's directory

    def lead(self, followers: list[CompilePlan]) -> None:
        """Decide for a stacked group (this plan's run and the ``followers``' runs, alike but for their
        seeds): their flocks step in one transition, so one decision per env, for the group's work, is
        every member's, kept in every member's manifest."""
        self.members += len(followers)
        self.outs += [plan.out for plan in followers]
        for plan in followers:
            plan._decisions, plan.members, plan.outs = self.decisions, self.members, self.outs

    @property
    def decisions(self) -> dict:
        """The decisions by env, those the run's manifest held first."""
        if self._decisions is None:
            self._decisions = dict(rundir.compile_plan_of(self.out)) if self.out is not None else {}
        return self._decisions

    def apply(self, env: FlockingEnv, role: str, flock_steps: int, *, compile_here: bool = True) -> FlockingEnv:
        """``env`` compiled where that pays, as the run's ``role`` env ("training", "quick
        evaluation", ...) running ``flock_steps`` flock-steps in all; ``compile_here=False``:
        decide only (``env`` is a stand-in for the envs of remote workers, which apply it)."""
        if not self.enabled:
            return env.eager()
        digest = graph_digest(env)
        taken = self.decisions.get(role)
        if taken is not None and taken["graph"] == digest:  # decided before in this run: its bits follow it
            return env.compile() if taken["compile"] and compile_here else env
        steps = -(-flock_steps * self.members // env.batch_size[0])  # in steps of this env's shape
        if env.backend != "dense":
            why = "eager: the cell list does not compile"
            decision = {"graph": digest, "compile": False, "steps": steps, "why": why}
        else:
            eager_s = statistics.median(env.step_seconds(PROBE_STEPS)[1:])
            decision = self.decide(digest, steps, eager_s, torch.get_num_threads())
        if decision["compile"] and compile_here:
            env.compile()
            first, *rest = env.step_seconds(PROBE_STEPS, compiled=True)
            compiled_s = statistics.median(rest)
            decision["measured"] = {"compile_s": first - compiled_s, "compiled_step_s": compiled_s}
            self._record().note(
                digest,
                _shape(env),
                compile_s=first - compiled_s,
                fresh=decision["cache"] == "fresh",
                threads=torch.get_num_threads(),
                eager_s=decision["eager_step_s"],
                compiled_s=compiled_s,
            )
        self.decisions[role] = decision
        print(f"flockrl: compile plan, {role} env ({_shape(env)}): {decision['why']}")
        for out in self.outs:
            if out is not None:
                rundir.write_compile_plan(out, self.decisions)
        return env

    def _record(self) -> MachineRecord:
        if self.record is None:
            self.record = MachineRecord()
        return self.record

    def decide(self, digest: str, steps: int, eager_s: float, threads: int) -> dict:
        """The decision for the graph ``digest`` (:func:`graph_digest`) making ``steps`` transitions
        whose eager step takes ``eager_s`` at ``threads`` threads, from this machine's record: what
        :meth:`apply` decides once it has measured the eager step. Its ``"why"`` says it in a line.

        Examples:
            >>> import tempfile
            >>> plan = CompilePlan(True, record=MachineRecord(Path(tempfile.mkdtemp()) / "compiles.json"))
            >>> decision = plan.decide("abc", 50_000, eager_s=1.4e-3, threads=1)
            >>> decision["compile"], decision["why"][:62]
            (True, 'compiled: 50,000 steps x (1.4 ms eager - 0.63 ms compiled, def')
        """
        record = self._record()
        entry = record.entry(digest) or {}
        recorded = entry.get("steps", {}).get(str(threads), {}).get("compiled_s")
        share = record.compiled_share()
        compiled_s = recorded if recorded is not None else eager_s * (share or COMPILED_SHARE)
        compiled_from = "recorded" if recorded is not None else ("machine's share" if share else "default share")
        hit = bool(entry) and entry.get("inductor_cache") == inductor_cache()
        fresh_s = entry.get("fresh_compile_s") or record.fresh_compile_s() or FRESH_COMPILE_S
        if hit:
            compile_s = entry.get("cached_compile_s") or CACHE_HIT_SHARE * fresh_s
            compile_from = "cache hit, " + ("recorded" if entry.get("cached_compile_s") else "estimated")
        else:
            compile_s = fresh_s
            known = entry.get("fresh_compile_s") or record.fresh_compile_s()
            compile_from = "fresh, " + ("recorded" if known else "default")
        worth = pays(steps, eager_s, compiled_s, compile_s)
        saved = steps * (eager_s - compiled_s)
        why = (
            f"{'compiled' if worth else 'eager'}: {steps:,} steps x ({eager_s * 1e3:.3g} ms eager - "
            f"{compiled_s * 1e3:.3g} ms compiled, {compiled_from}) = {saved:.3g} s saved "
            f"{'>' if worth else '<='} {compile_s:.3g} s to compile ({compile_from})"
        )
        return {
            "graph": digest,
            "compile": worth,
            "steps": steps,
            "eager_step_s": eager_s,
            "compiled_step_s": compiled_s,
            "compile_s": compile_s,
            "cache": "hit" if hit else "fresh",
            "why": why,
        }


def _shape(env: FlockingEnv) -> str:
    return f"B={env.batch_size[0]} N={env.n_agents} K={env.aggregation.K}"
