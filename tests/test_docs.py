"""Every public name of flockrl documents itself in TorchRL's manner: a one-line summary, an
``Args:`` section with one entry per argument (its default said), and an ``Examples:`` section
whose example runs, here, as a doctest. A name added to ``flockrl._PUBLIC`` without them fails."""

import doctest
import inspect
import re

import pytest

import flockrl

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
#: A section's entry: ``name (type, optional): ...`` or ``name: ...`` (``*args``, ``**kwargs`` too).
ENTRY = re.compile(r"^    (\*{0,2}\w+)(?: \([^)]*\))?:")
SECTIONS = ("Args:", "Keyword Args:")


def _arguments(obj) -> dict[str, inspect.Parameter]:
    """The arguments a user passes: a function's, or a class's constructor's (none where the class
    keeps its base's, as an exception does)."""
    if inspect.isclass(obj):
        init = obj.__dict__.get("__init__") or next(
            (c.__dict__["__init__"] for c in obj.__mro__[1:] if "__init__" in c.__dict__), None
        )
        if init is None or not getattr(init, "__module__", "").startswith("flockrl"):
            return {}
        obj = init
    found = {}
    for p in inspect.signature(obj).parameters.values():
        if p.name in ("self", "cls"):
            continue
        star = {p.VAR_POSITIONAL: "*", p.VAR_KEYWORD: "**"}.get(p.kind, "")
        found[star + p.name] = p
    return found


def _entries(doc: str) -> dict[str, str]:
    """The ``Args:`` and ``Keyword Args:`` entries of a docstring: name -> its text."""
    entries, name, inside = {}, None, False
    for line in doc.splitlines():
        if line in SECTIONS:
            inside, name = True, None
        elif inside and line and not line.startswith(" "):
            inside = False
        elif inside and (match := ENTRY.match(line)):
            name = match.group(1)
            entries[name] = line
        elif inside and name is not None and line.startswith("        "):
            entries[name] += " " + line.strip()
    return entries


@pytest.mark.parametrize("name", flockrl.__all__)
def test_the_public_name_is_documented(name):
    obj = getattr(flockrl, name)
    doc = inspect.getdoc(obj) or ""
    summary = doc.split("\n\n")[0]
    assert summary and "\n" not in summary and summary.endswith("."), f"{name}: the summary is not one line"
    arguments, entries = _arguments(obj), _entries(doc)
    if arguments:
        assert any(s in doc.splitlines() for s in SECTIONS), f"{name} takes arguments and has no Args: section"
    missing = sorted(set(arguments) - set(entries))
    assert not missing, f"{name}: the arguments {missing} have no Args: entry"
    if not any(a.startswith("**") for a in arguments):  # else an entry may name what ``**kwargs`` takes
        stale = sorted(set(entries) - set(arguments))
        assert not stale, f"{name}: the Args: entries {stale} name no argument"
    undefaulted = [a for a, p in arguments.items() if p.default is not p.empty and "Defaults to" not in entries[a]]
    assert not undefaulted, f"{name}: the Args: entries of {undefaulted} do not say their default"
    assert "Examples:" in doc.splitlines(), f"{name} has no Examples: section"


@pytest.mark.parametrize("name", flockrl.__all__)
def test_the_example_runs(name):
    obj = getattr(flockrl, name)
    (test,) = doctest.DocTestFinder(recurse=False).find(obj, name, globs={})
    assert test.examples, f"{name}'s docstring has no example"
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    runner.run(test)
    assert runner.summarize(verbose=False).failed == 0, f"{name}'s example failed (its output is above)"
