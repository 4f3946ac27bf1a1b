"""What a dataclass says of its fields: the comment after each field (or its
``metadata["doc"]``) and the class's docstring, read from the source. ``--help`` shows them and
the plugin schema cache stores them. Torch-free, and free of flockrl.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import io
import textwrap
import tokenize


def field_docs(cls: type) -> dict[str, str]:
    """Each field of the dataclass ``cls``: its description ('' where it has none)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):  # the subclass's comment wins, the base's is kept otherwise
        docs.update((_source_docs(klass) or ("", {}))[1])
    fields = dataclasses.fields(cls)
    docs.update({f.name: f.metadata["doc"] for f in fields if "doc" in f.metadata})
    return {f.name: docs.get(f.name, "") for f in fields}


def class_doc(cls: type) -> str:
    """The first paragraph, on one line, of the docstring written in ``cls``'s source ('' without
    one; a dataclass's generated signature does not count); for a class without source, of its
    ``__doc__``."""
    found = _source_docs(cls)
    return _first_paragraph(cls.__doc__ or "") if found is None else found[0]


@functools.cache
def _source_docs(cls: type) -> tuple[str, dict[str, str]] | None:
    """``cls``'s own docstring (its first paragraph) and the comment after each field it declares; None
    for a class without source (a builtin, or one made at run time)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return None
    tree = ast.parse(source).body[0]
    if not isinstance(tree, ast.ClassDef):
        return "", {}
    comments: dict[int, str] = {}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("#").strip()
    docs = {}
    for stmt in tree.body:
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            said = [comments[line] for line in range(stmt.lineno, stmt.end_lineno + 1) if line in comments]
            if said:
                docs[stmt.target.id] = " ".join(said)
    return _first_paragraph(ast.get_docstring(tree) or ""), docs


def _first_paragraph(docstring: str) -> str:
    return " ".join(docstring.strip().split("\n\n", 1)[0].split())
