"""The package's structure holds: no import cycle, the library never imports the app, no module
much over 350 lines, a thin entry point, no private TorchRL attribute, each list of allowed values
written once, and a torch-free config."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1] / "flockrl"
LIBRARY = ("flockrl.sim", "flockrl.learn", "flockrl.archive", "flockrl.flight")
MAX_LINES = 360


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return found


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """The flockrl modules ``name`` imports, at module level or inside functions."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base for alias in node.names]
        else:
            continue
        found |= {t for t in targets if t in MODULES and t != name}
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_no_import_cycle():
    """Depth-first search over every import, function-level ones included."""
    state, cycles = {}, []

    def visit(node, stack):
        state[node] = "open"
        for target in GRAPH[node]:
            if target == "flockrl":  # the package's face, lazy: it imports nothing when imported
                continue
            if state.get(target) == "open":
                cycles.append(stack[stack.index(target) :] + [target])
            elif target not in state:
                visit(target, stack + [target])
        state[node] = "done"

    for name in GRAPH:
        if name not in state:
            visit(name, [name])
    assert not cycles, cycles


def test_the_library_never_imports_the_app():
    upward = {
        (n, t) for n, targets in GRAPH.items() if n.startswith(LIBRARY) for t in targets if t.startswith("flockrl.app")
    }
    assert not upward, sorted(upward)


def test_modules_stay_readable():
    long = {name: n for name, path in MODULES.items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, long
    assert len(MODULES["flockrl.app.cli"].read_text().splitlines()) <= 160


def test_no_private_torchrl_attribute():
    private = re.compile(r"\.(_carrier|_traj_pool|_final_rollout|_policy_output_keys|_shuttle)\b")
    found = [
        f"{name}:{k + 1}"
        for name, path in MODULES.items()
        for k, line in enumerate(path.read_text().splitlines())
        if private.search(line)
    ]
    assert not found, found


def test_each_list_of_allowed_values_is_written_once():
    """A tuple of two or more string literals of flockrl.options stands nowhere else in the package."""
    from flockrl import options

    lists = {name: value for name, value in vars(options).items() if name.isupper() and isinstance(value, tuple)}
    elsewhere = []
    for name, path in MODULES.items():
        if name == "flockrl.options":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Tuple, ast.List)) and len(node.elts) >= 2:
                values = tuple(e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str))
                if len(values) >= 2 and any(set(values) <= set(allowed) for allowed in lists.values()):
                    elsewhere.append(f"{name}:{node.lineno}: {values}")
    assert not elsewhere, elsewhere


def test_the_config_group_files_offer_the_options_the_library_knows():
    from flockrl import options

    conf = ROOT.parent / "conf"
    assert sorted(p.stem for p in (conf / "expert").glob("*.yaml")) == sorted(options.EXPERTS)
    assert sorted(p.stem for p in (conf / "logger").glob("*.yaml")) == sorted(options.LOGGERS)
    assert sorted(p.stem for p in (conf / "viewer").glob("*.yaml")) == sorted(options.VIEWERS)


@pytest.mark.parametrize(
    "module",
    [
        "flockrl.app.config",
        "flockrl.app.config.config_store",
        "flockrl.app.cli",
        "flockrl.app.results.protocol",
        "flockrl.app.rundir",
        "flockrl.app.rundir.callback",
    ],
)
def test_the_config_side_imports_no_torch(module):
    code = f"import sys, {module}; print(sorted(m for m in ('torch', 'torchrl', 'tensordict') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out
