"""The layers of DESIGN §8, held by an import check over the source tree.

common/ (contract, bus, service base, robot facts) <- training/ (datasets, models, checkpoint
formats) <- services/ (processes) <- htd/ (the CLI). Nothing imports upward, and no module
imports another module's private (`_name`) name. Function-level imports count as much as
top-level ones: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import NamedTuple

import pytest

from tests.conftest import ROOT

#: package -> the packages it may import from (besides itself and third-party code)
ALLOWED: dict[str, frozenset[str]] = {
    "common": frozenset(),
    "training": frozenset({"common"}),
    "services": frozenset({"common", "training"}),
    "htd": frozenset({"common", "training", "services"}),
}
PACKAGES = tuple(ALLOWED)


class Import(NamedTuple):
    module: str  # the importing module, dotted
    line: int
    target: str  # the imported module, dotted
    name: str | None  # the imported name (from-imports), else None


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path) -> list[Import]:
    """Every import in `path`, with relative imports resolved to absolute module names."""
    module = module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found: list[Import] = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            found += [Import(module, node.lineno, a.name, None) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found += [Import(module, node.lineno, base, a.name) for a in node.names]
    return found


def all_imports(root: Path) -> list[Import]:
    return [
        imp
        for pkg in PACKAGES
        for path in sorted((root / pkg).rglob("*.py"))
        for imp in imports_of(path, root)
    ]


def upward(imp: Import) -> bool:
    src, dst = imp.module.split(".")[0], imp.target.split(".")[0]
    return dst in ALLOWED and dst != src and dst not in ALLOWED[src]


def private(imp: Import, root: Path) -> bool:
    """A `_name` imported from another of the project's modules (a submodule named `_x` is
    not a name; third-party code is its own business)."""
    if imp.name is None or not imp.name.startswith("_") or imp.name.startswith("__"):
        return False
    if imp.target.split(".")[0] not in (*ALLOWED, "tests"):
        return False
    if imp.target == imp.module:
        return False
    target = root / Path(*imp.target.split("."))
    return not (target / imp.name).with_suffix(".py").exists()


def test_nothing_imports_upward() -> None:
    bad = [f"{i.module}:{i.line} imports {i.target}" for i in all_imports(ROOT) if upward(i)]
    assert not bad, "imports against DESIGN §8's layers:\n" + "\n".join(bad)


def test_no_private_names_across_modules() -> None:
    tests = [imp for p in sorted((ROOT / "tests").glob("*.py")) for imp in imports_of(p, ROOT)]
    found = all_imports(ROOT) + tests
    bad = [f"{i.module}:{i.line} imports {i.target}.{i.name}" for i in found if private(i, ROOT)]
    assert not bad, "private names imported from another module:\n" + "\n".join(bad)


def test_runtime_code_never_imports_a_benchmark() -> None:
    def is_bench(module: str) -> bool:
        return module.rpartition(".")[2].startswith("bench")

    bad = [
        f"{i.module}:{i.line} imports {i.target}"
        for i in all_imports(ROOT)
        if is_bench(i.target)
        and not is_bench(i.module)
        and i.module != "htd.cli"
        and not i.module.startswith("htd.bench")
    ]
    assert not bad, "runtime modules importing benchmark modules:\n" + "\n".join(bad)


@pytest.mark.parametrize(
    ("src", "code", "why"),
    [
        ("common/x.py", "from services.sim import model\n", "upward"),
        ("common/x.py", "def f():\n    import htd.registry\n", "upward"),
        ("training/x.py", "from services.lbc.rl import Net\n", "upward"),
        ("services/a/x.py", "from htd.collect import run\n", "upward"),
        ("services/a/x.py", "from ..b.y import _helper\n", "private"),
        ("htd/x.py", "from .collect import _with_overrides\n", "private"),
    ],
)
def test_the_check_catches_each_kind(tmp_path: Path, src: str, code: str, why: str) -> None:
    """The checker itself: each kind of violation, written into a scratch tree, is found."""
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    path = tmp_path / src
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(code)
    found = imports_of(path, tmp_path)
    check = upward if why == "upward" else (lambda i: private(i, tmp_path))
    assert any(check(i) for i in found), found


def test_allowed_imports_pass(tmp_path: Path) -> None:
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
    path = tmp_path / "services" / "x.py"
    path.write_text("from common.bus import Bus\nfrom training.models import htd\nimport numpy\n")
    (tmp_path / "services" / "_sub.py").write_text("")
    found = imports_of(path, tmp_path)
    assert not any(upward(i) or private(i, tmp_path) for i in found)
