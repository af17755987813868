"""The house rules, as tests: import directions, no circles, module size, docs that match.

Rules (docs/ARCHITECTURE.md, "Import directions"):
- ``core`` never imports ``app``;
- the two front ends (``app.api`` and ``app.viewer``) never import each other and meet only
  in ``app.service``; the service imports neither; only ``app.cli`` wires them together;
- no import circle between modules (module-level or inside functions: a lazy import that
  closes a loop is still a loop);
- no module over ~500 lines without a reason at its top (a docstring line starting with
  ``Why this module is long:``);
- every module of ``core/`` and ``app/`` is named in docs/ARCHITECTURE.md, and every module
  the page names exists.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("core", "app")
MAX_LINES = 550  # "~500": a little slack before a reason is required
LONG_REASON = "Why this module is long:"


def _modules() -> dict[str, Path]:
    """Dotted name (``core.cpd``, ``app.service``) -> file, for every module of the packages."""
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module an imported dotted name lands in (longest known prefix)."""
    if name.startswith("shapespace."):
        name = name[len("shapespace.") :]
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        candidate = ".".join(parts[:k])
        if candidate in MODULES:
            return candidate
    return None


def _imports(module: str) -> set[str]:
    """Project modules imported anywhere in ``module`` (incl. function-level imports)."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found: set[str] = set()
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = module.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join(base + ([node.module] if node.module else []))
            else:
                prefix = node.module or ""
            names = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
        for n in names:
            target = _resolve(n)
            if target is not None and target != module:
                found.add(target)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _parents(module: str) -> set[str]:
    """A package imports its ``__init__`` parents implicitly; those edges are not choices."""
    parts = module.split(".")
    return {".".join(parts[:k]) for k in range(1, len(parts))}


def test_the_tree_is_found():
    assert "core.cpd" in MODULES and "app.cli" in MODULES
    assert any("core.cpd" in deps for deps in GRAPH.values())


def test_core_never_imports_app():
    bad = sorted(
        f"{m} -> {d}" for m, deps in GRAPH.items() if _within(m, "core")
        for d in deps if _within(d, "app")
    )
    assert not bad, "core imports app: " + ", ".join(bad)


@pytest.mark.parametrize(
    ("source", "forbidden"),
    [
        ("app.api", "app.viewer"),
        ("app.viewer", "app.api"),
        ("app.service", "app.api"),
        ("app.service", "app.viewer"),
        ("app.service", "app.cli"),
        ("app.api", "app.cli"),
        ("app.viewer", "app.cli"),
    ],
)
def test_front_ends_meet_only_in_the_service(source: str, forbidden: str):
    bad = sorted(
        f"{m} -> {d}" for m, deps in GRAPH.items() if _within(m, source)
        for d in deps if _within(d, forbidden)
    )
    assert not bad, f"{source} must not import {forbidden}: " + ", ".join(bad)


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    # A module importing its own package's __init__ (e.g. to re-export) is not a circle of
    # design, but a package __init__ that imports a child which imports the __init__ back is.
    graph = {m: {d for d in deps if d not in _parents(m)} for m, deps in GRAPH.items()}
    cycles = _cycles(graph)
    assert not cycles, "import circles: " + "; ".join(" <-> ".join(c) for c in cycles)


def test_cycle_finder_can_fail():
    assert _cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]


def test_modules_are_small_or_say_why():
    long = []
    for m, path in MODULES.items():
        text = path.read_text(encoding="utf-8")
        n = text.count("\n")
        if n > MAX_LINES:
            doc = ast.get_docstring(ast.parse(text)) or ""
            if LONG_REASON not in doc:
                long.append(f"{m} ({n} lines)")
    assert not long, f"over {MAX_LINES} lines without '{LONG_REASON}': " + ", ".join(long)


def test_architecture_page_names_every_module():
    page = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    named = set(re.findall(r"`((?:core|app)/[A-Za-z0-9_/]+\.py)`", page))
    # A tiny __init__/__main__ (a docstring and a line or two) is not a room of its own.
    files = {
        str(p.relative_to(ROOT)) for p in MODULES.values()
        if p.name not in ("__init__.py", "__main__.py")
        or p.read_text(encoding="utf-8").count("\n") > 15
    }
    missing = sorted(files - named)
    stale = sorted(n for n in named - files if not (ROOT / n).exists())
    assert not missing, "docs/ARCHITECTURE.md does not name: " + ", ".join(missing)
    assert not stale, "docs/ARCHITECTURE.md names modules that do not exist: " + ", ".join(stale)
