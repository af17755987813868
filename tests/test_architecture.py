"""The house rules, as tests: import directions, no circles, module size, docs that match.

Rules (docs/ARCHITECTURE.md, "Import directions"):
- ``core`` never imports ``app``;
- the two front ends (``app.api`` and ``app.viewer``) never import each other and meet only
  in ``app.service``; the service imports neither; only ``app.cli`` wires them together;
- no import circle between modules (module-level or inside functions: a lazy import that
  closes a loop is still a loop);
- within ``core`` the packages are layers (``CORE_LAYERS``, lowest first): a module imports
  only from its own package or from lower layers;
- a name starting with ``_`` (a private module or helper) is imported only inside the package
  that defines it;
- ``core`` keeps at most a dozen loose modules; each package's ``__init__`` names its public
  functions (``__all__``), and every name there exists;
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
    """Dotted name (``core.registration.cpd``, ``app.service``) -> file, for every module."""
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
    assert "core.registration.cpd" in MODULES and "app.cli" in MODULES
    assert any("core.registration.cpd" in deps for deps in GRAPH.values())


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
        # the live Foxglove server is a third front end, under the same rules
        ("app.live", "app.api"),
        ("app.live", "app.viewer"),
        ("app.live", "app.cli"),
        ("app.api", "app.live"),
        ("app.viewer", "app.live"),
        ("app.service", "app.live"),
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


# core's layers, lowest first. A package or loose module may import only itself and what is
# listed before it (docs/ARCHITECTURE.md, "Layers").
CORE_LAYERS = (
    "core._moved",
    "core.errors",
    "core.transforms",
    "core.executors",
    "core.data",
    "core.metrics",
    "core.registration",
    "core.space",
    "core.grasping",
    "core.fit",
    "core.perception",
    "core.robot",
    "core.evaluation",
)


def _layer(module: str) -> int | None:
    for i, unit in enumerate(CORE_LAYERS):
        if _within(module, unit):
            return i
    return None


def test_every_core_module_has_a_layer():
    homeless = sorted(m for m in MODULES if _within(m, "core") and m != "core"
                      and _layer(m) is None)
    assert not homeless, "modules outside CORE_LAYERS: " + ", ".join(homeless)


def _upward(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for m, deps in graph.items():
        lm = _layer(m)
        if lm is None:
            continue
        for d in deps:
            ld = _layer(d)
            if ld is not None and ld > lm:
                bad.append(f"{m} -> {d}")
    return sorted(bad)


def test_core_layers_only_look_down():
    bad = _upward(GRAPH)
    assert not bad, "a lower core package imports a higher one: " + ", ".join(bad)


def test_layer_check_can_fail():
    assert _upward({"core.data.io": {"core.fit.inference"}}) == [
        "core.data.io -> core.fit.inference"]
    assert _upward({"core.fit.inference": {"core.data.io"}}) == []


def _package_of(module: str) -> str:
    """The unit privacy is judged by: ``core.<package>`` or ``app.<package>``; a loose module
    of ``core/`` (``core.errors``) belongs to ``core`` itself."""
    top = ".".join(module.split(".")[:2])
    if top in MODULES and MODULES[top].name != "__init__.py":
        return top.split(".")[0]
    return top


def _private_imports(module: str) -> list[str]:
    """``from X import _name`` / ``import X._mod`` in ``module`` where X lies in another
    package (``core.fit`` importing ``core.data.categories._geometry``, say)."""
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    bad = []
    for node in ast.walk(tree):
        pairs: list[tuple[str, str]] = []
        if isinstance(node, ast.ImportFrom) and not node.level and node.module:
            pairs = [(node.module, a.name) for a in node.names]
        elif isinstance(node, ast.Import):
            pairs = [(a.name, "") for a in node.names]
        for mod, name in pairs:
            target = _resolve(mod)
            if target is None or _package_of(target) == _package_of(module):
                continue
            inner = mod.removeprefix("shapespace.").split(".")[2:]
            private = [p for p in [*inner, name] if p.startswith("_") and not p.startswith("__")]
            if private:
                bad.append(f"{module} imports {mod}{'.' + name if name else ''}")
    return bad


def test_private_names_stay_in_their_package():
    bad = sorted(b for m in MODULES for b in _private_imports(m))
    assert not bad, "private names imported across packages: " + "; ".join(bad)


def test_loose_core_modules_are_few_and_packages_many():
    loose = sorted(p.name for p in (ROOT / "core").glob("*.py") if p.name != "__init__.py")
    packages = sorted(p.name for p in (ROOT / "core").iterdir() if (p / "__init__.py").exists())
    assert len(loose) <= 12, f"{len(loose)} loose modules in core/: {loose}"
    assert len(packages) >= 5, f"core/ has only {packages}"


def test_each_core_package_names_its_public_face():
    import importlib

    for init in sorted((ROOT / "core").glob("*/__init__.py")):
        name = f"shapespace.core.{init.parent.name}"
        mod = importlib.import_module(name)
        public = getattr(mod, "__all__", None)
        assert public, f"{name} has no __all__"
        missing = [n for n in public if not hasattr(mod, n)]
        assert not missing, f"{name}.__all__ names what it lacks: {missing}"
        assert not [n for n in public if n.startswith("_")], f"{name} exports private names"


def test_tests_mirror_the_packages():
    """Every package of core and app has its folder under tests/ (tests/core/fit, ...)."""
    missing = []
    for pkg in sorted({_package_of(m) for m in MODULES if m.count(".") >= 1}):
        if (ROOT / pkg.replace(".", "/") / "__init__.py").exists():
            if not (ROOT / "tests" / pkg.replace(".", "/")).is_dir():
                missing.append(pkg)
    assert not missing, "no tests/ folder for: " + ", ".join(missing)
