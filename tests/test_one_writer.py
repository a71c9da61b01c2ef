"""One writer of annotations: only `conedata/labels/write.py` puts or deletes `annotations/<name>.json`.

Keeping the replaced version in `history/`, the `returned/` marker in step and the conditional
put is one sequence; a module that writes the key itself is a second copy of it. The scan reads
the source (ast) of conedata/, app/ and cli.py and follows a key into a store call: built by
`annotation_key(...)` (under any alias) or from the `ANNOTATIONS` prefix, held in a variable, a
loop over such keys, a key the function tests for being an annotation's (`annotation_name(k)`,
`k.startswith(ANNOTATIONS)`), or passed to a local helper that puts its argument. A second test
runs the writers on a store that refuses an annotation write from anywhere else, which catches
what no scan of names can (a key read from a listing of another store).
"""

from __future__ import annotations

import ast
import inspect
import json
import textwrap
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest

from conedata import clean, layout
from conedata.copy import copy
from conedata.labels import Precondition, history, review_annotation, save_annotation
from conedata.storage import LocalStore
from conedata.synth.demo import write_demo_store

ROOT = Path(__file__).resolve().parent.parent
WRITER = Path("conedata/labels/write.py")
# Store calls that write or delete the object their first argument (or `key`/`keys`) names.
WRITES = {"put", "delete", "delete_many"}
# Names that make an annotation key, or hold its prefix, in conedata.layout.
KEY_MAKERS = {"annotation_key"}
PREFIX_NAMES = {"ANNOTATIONS"}
TESTERS = {"annotation_name"}


def _aliases(tree: ast.Module) -> tuple[set[str], set[str], set[str]]:
    """The local names of the key makers, the prefix and the testers (`import ... as ...` too)."""
    makers, prefixes, testers = set(KEY_MAKERS), set(PREFIX_NAMES), set(TESTERS)
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            for a in node.names:
                for group, names in ((makers, KEY_MAKERS), (prefixes, PREFIX_NAMES),
                                     (testers, TESTERS)):
                    if a.name in names:
                        group.add(a.asname or a.name)
    return makers, prefixes, testers


def _name(node: ast.AST) -> str | None:
    """`f` of `f` or of `x.y.f`."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return node.attr
    return None


def _key_arg(call: ast.Call) -> ast.expr | None:
    for kw in call.keywords:
        if kw.arg in ("key", "keys"):
            return kw.value
    return call.args[0] if call.args else None


def _scopes(tree: ast.Module) -> Iterator[ast.AST]:
    yield tree
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node


def _own_nodes(scope: ast.AST) -> Iterator[ast.AST]:
    """The nodes of `scope`, lambdas and comprehensions included, not of functions nested in it."""
    todo = list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        yield node
        if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            todo.extend(ast.iter_child_nodes(node))


def writes_in(source: str) -> list[int]:
    """The lines of `source` that put or delete an annotation key."""
    tree = ast.parse(source)
    makers, prefixes, testers = _aliases(tree)
    # Local helpers that pass one of their parameters as the key of a store write: name -> index.
    helpers: dict[str, int] = {}
    found: set[int] = set()
    for _ in range(3):  # a helper of a helper
        for scope in _scopes(tree):
            tainted: set[str] = set()  # names holding annotation keys
            tested: set[str] = set()  # ast.dump of expressions tested for being annotation keys
            nodes = list(_own_nodes(scope))
            for node in nodes:
                if isinstance(node, ast.Call) and _name(node.func) in testers and node.args:
                    tested.add(ast.dump(node.args[0]))
                if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                        and node.func.attr == "startswith" and node.args
                        and any(_name(n) in prefixes for n in ast.walk(node.args[0]))):
                    tested.add(ast.dump(node.func.value))

            def is_key(expr: ast.AST, tainted: set[str] = tainted, tested: set[str] = tested) -> bool:
                for n in ast.walk(expr):
                    if isinstance(n, ast.Call) and _name(n.func) in makers:
                        return True
                    if isinstance(n, ast.Attribute) and n.attr in makers:  # a property of that name
                        return True
                    if isinstance(n, ast.Name) and n.id in prefixes | tainted:
                        return True
                    if isinstance(n, ast.Attribute) and n.attr in prefixes:
                        return True
                    if isinstance(n, ast.expr) and ast.dump(n) in tested:
                        return True
                return False

            for _ in range(4):  # a variable set from another
                for node in nodes:
                    targets: list[ast.expr] = []
                    if isinstance(node, ast.Assign) and is_key(node.value):
                        targets = list(node.targets)
                    value = (node.value if isinstance(node, ast.AnnAssign | ast.NamedExpr)
                             else node.iter if isinstance(node, ast.For | ast.comprehension)
                             else None)
                    if value is not None and is_key(value):
                        targets = [node.target]  # type: ignore[union-attr]
                    for t in targets:
                        tainted.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
            params = ([a.arg for a in scope.args.posonlyargs + scope.args.args]
                      if isinstance(scope, ast.FunctionDef | ast.AsyncFunctionDef) else [])
            for node in nodes:
                if not isinstance(node, ast.Call):
                    continue
                callee = _name(node.func)
                if isinstance(node.func, ast.Attribute) and callee in WRITES:
                    arg = _key_arg(node)
                elif callee in helpers and len(node.args) > helpers[callee]:
                    arg = node.args[helpers[callee]]
                else:
                    continue
                if arg is None:
                    continue
                if is_key(arg):
                    found.add(node.lineno)
                elif (isinstance(arg, ast.Name) and arg.id in params
                      and isinstance(scope, ast.FunctionDef | ast.AsyncFunctionDef)):
                    helpers[scope.name] = params.index(arg.id)
    return sorted(found)


# --- the scanner catches the ways annotations were written before the one writer ---------------

CAUGHT = {
    "a direct put": """
        from conedata.layout import annotation_key
        def save(store, name, ann):
            store.put(annotation_key(name), ann.to_json(), if_match="e")
    """,
    "an alias and a lambda": """
        from conedata.layout import annotation_key as ak
        def save(store, name, ann):
            return returns.write(store, name, None, ann, lambda: store.put(ak(name), b"x"))
    """,
    "a key in a variable": """
        from conedata import layout
        def act(store, item):
            key = layout.annotation_key(item.name)
            other = key
            store.put(other, b"x", if_match="e")
    """,
    "a key built from the prefix": """
        from conedata.layout import ANNOTATIONS as ANN
        def drop(store, name):
            store.delete(f"{ANN}{name}.json")
    """,
    "a loop over a listing": """
        from conedata import layout
        def wipe(store):
            for key in store.list(layout.ANNOTATIONS):
                store.delete(key)
    """,
    "a batch delete": """
        from conedata import layout
        def wipe(store, names):
            store.delete_many([layout.annotation_key(n) for n in names])
    """,
    "a local helper": """
        from conedata.layout import annotation_key
        def demo(store, crops):
            def create(key, data):
                store.put(key, data, if_none_match=True)
            for crop in crops:
                create(annotation_key(crop.name), crop.ann)
    """,
    "a key the function tests": """
        from conedata import layout
        def one(dst, entry, data):
            name = layout.annotation_name(entry.key)
            if name is not None:
                history.keep(dst, name, data)
            dst.put(entry.key, data, if_match=None)
    """,
    "a key tested by its prefix": """
        from conedata import layout
        def one(dst, key, data):
            if key.startswith(layout.ANNOTATIONS):
                dst.put(key=key, data=data)
    """,
}

LEFT = {
    "other prefixes": """
        from conedata.layout import claim_key, gold_key
        def f(store, name, data):
            store.put(claim_key(name), data)
            store.delete(gold_key(name))
    """,
    "a read of an annotation": """
        from conedata.layout import annotation_key
        def f(store, name):
            data, etag = store.get(annotation_key(name))
            store.put("claims/x.json", data)
    """,
    "the writer's own function": """
        from conedata.labels import write
        def f(store, name, ann):
            write.annotation(store, name, ann)
    """,
}


@pytest.mark.parametrize("case", sorted(CAUGHT))
def test_the_scan_catches(case: str) -> None:
    assert writes_in(textwrap.dedent(CAUGHT[case])), case


@pytest.mark.parametrize("case", sorted(LEFT))
def test_the_scan_leaves(case: str) -> None:
    assert writes_in(textwrap.dedent(LEFT[case])) == [], case


def _sources() -> Iterator[Path]:
    for folder in ("conedata", "app"):
        yield from sorted((ROOT / folder).rglob("*.py"))
    yield ROOT / "cli.py"




def test_one_writer_of_annotations() -> None:
    found = {path.relative_to(ROOT): writes_in(path.read_text()) for path in _sources()}
    offenders = [f"{path}:{line}" for path, lines in found.items()
                 if path != WRITER for line in lines]
    assert offenders == []
    assert found[WRITER], "the scan finds the writer's own puts"


def _caller_of_store() -> Path:
    """The file of the first frame outside conedata/storage/ and this test: who wrote."""
    for frame in inspect.stack(0)[2:]:
        path = Path(frame.filename).resolve()
        if "storage" not in path.parts and path != Path(__file__).resolve():
            return path
    raise AssertionError("no caller")


class OneWriterStore(LocalStore):
    """A folder store that records which file put or deleted each annotation key."""

    def __init__(self, root: Path) -> None:
        super().__init__(root)
        self.writers: list[str] = []

    def _saw(self, key: str) -> None:
        if layout.annotation_name(key) is not None:
            self.writers.append(str(_caller_of_store().relative_to(ROOT)))

    def put(self, key: str, data: bytes, **kw: Any) -> str:
        self._saw(key)
        return super().put(key, data, **kw)

    def delete(self, key: str, **kw: Any) -> None:
        self._saw(key)
        super().delete(key, **kw)

    def delete_many(self, keys: Sequence[str]) -> None:
        for key in keys:
            self._saw(key)
        super().delete_many(keys)


def test_every_writer_goes_through_the_one(tmp_path: Path) -> None:
    """Demo, save, review, clean, restore and copy, run for real: each writes annotations, and
    each write comes from the one writer (copy's keys come from a listing, out of any scan's
    sight)."""
    store, dst = OneWriterStore(tmp_path / "a"), OneWriterStore(tmp_path / "b")
    seen = 0

    def wrote(step: str) -> None:
        nonlocal seen
        assert len(store.writers) + len(dst.writers) > seen, f"{step} wrote no annotation"
        seen = len(store.writers) + len(dst.writers)

    write_demo_store(store, 8, 0, progress=False)
    wrote("demo")
    names = sorted(n for k in store.list(layout.ANNOTATIONS) if (n := layout.annotation_name(k)))
    first, second = names[0], names[1]
    data, etag = store.get(layout.annotation_key(first))
    body = json.loads(data)
    saved = save_annotation(store, first, body, labeler="rita", role="reviewer",
                            precondition=Precondition(if_match=etag),
                            size=(body["width"], body["height"]))
    wrote("save")
    review_annotation(store, first, {"state": "returned", "note": "the tip"}, by="rita",
                      role="reviewer", if_match=saved.etag)
    wrote("review")
    _, items = clean.find(store, [clean.parse_rule("labeler:synth")])
    picked = [i for i in items if i.name == second]
    clean.act(store, picked, "requeue", rules=["labeler:synth"])
    assert picked[0].done == "returned"
    wrote("clean")
    history.restore(store, first)
    wrote("restore")
    copy(store, dst)
    wrote("copy")
    assert set(store.writers) | set(dst.writers) == {str(WRITER)}
