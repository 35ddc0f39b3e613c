"""The import structure docs/DESIGN.md describes: packages depend downward only, and inside ``physics/``
each module imports only those listed above it (no exception, not even at call time). Read from the
source with ``ast`` (function-level imports included), so a new upward import or import cycle fails here."""
import ast
import re
from pathlib import Path

import pytest

import monoforce

SRC = Path(monoforce.__file__).parent
DESIGN = SRC.parents[1] / "docs" / "DESIGN.md"

#: DESIGN.md's layer diagram as ranks: a package imports only packages of a lower rank (viz: see below)
RANK = {"errors": 0, "utils": 1, "geometry": 1, "physics": 2, "data": 3, "world": 4, "encoder": 5, "model": 6,
        "learn": 7, "evaluate": 8, "plan": 8, "ros": 8, "cli": 9}
#: narrower than their rank: the encoder knows nothing of physics, data imports no physics
ONLY = {"encoder": {"errors", "utils", "geometry"}, "data": {"errors", "utils", "geometry"}}


def _imports(path: Path):
    """``(target, lineno)`` of every import of a monoforce module in ``path``, as paths relative to SRC
    (``"physics/terrain"``, ``"model"``)."""
    rel = path.relative_to(SRC).with_suffix("").parts
    pkg = list(rel[:-1])
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.ImportFrom):
            if n.level == 0:
                if not (n.module or "").startswith("monoforce."):
                    continue
                base = n.module.split(".")[1:]
            else:
                base = pkg[:len(pkg) - (n.level - 1)] + [m for m in (n.module or "").split(".") if m]
            targets = [base + [a.name] for a in n.names] if n.module is None else [base]  # from . import kernel
            for t in targets:
                yield "/".join(t), n.lineno
        elif isinstance(n, ast.Import):
            for a in n.names:
                if a.name.startswith("monoforce."):
                    yield "/".join(a.name.split(".")[1:]), n.lineno


def test_packages_depend_downward_only():
    bad = []
    for f in sorted(SRC.rglob("*.py")):
        rel = f.relative_to(SRC)
        me = rel.parts[0].removesuffix(".py")
        if me == "__init__" or me == "viz":  # the package's re-exports; viz may import any layer
            continue
        for target, line in _imports(f):
            other = target.split("/")[0]
            if other == me:
                continue
            if other == "viz":
                ok = me in ("cli", "evaluate")
            else:
                ok = RANK[other] < RANK[me] and other in ONLY.get(me, RANK)
            if not ok:
                bad.append(f"{rel}:{line} imports {target}")
    assert not bad, bad


def test_physics_modules_import_only_those_above_them():
    if not DESIGN.is_file():
        pytest.skip("docs/DESIGN.md is not beside the installed package (not a checkout)")
    block = DESIGN.read_text().split("Inside `physics/`", 1)[1].split("```", 2)[1]
    order = [m.group(1) for m in re.finditer(r"^(\w+)\.py", block, re.M)]
    files = sorted(p.stem for p in (SRC / "physics").glob("*.py") if p.stem != "__init__")
    assert sorted(order) == files, "docs/DESIGN.md's physics module list names every module once"
    bad = []
    for m in order:
        for target, line in _imports(SRC / "physics" / f"{m}.py"):
            parts = target.split("/")
            if parts[0] != "physics" or len(parts) < 2 or parts[1] == m:
                continue
            if order.index(parts[1]) > order.index(m):
                bad.append(f"physics/{m}.py:{line} imports {parts[1]}, listed below it")
    assert not bad, bad
