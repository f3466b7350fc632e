"""The layers of the package, checked on its source: which way imports run (README: Architecture).

Every import is counted, at module level or inside a function, relative or absolute, and
`from pgservice import x` as the module x: the engine imports nothing of pgservice outside it
but the ground floor (errors, safe_yaml), tracking imports no orchestration, only tracking/
talks to MLflow and only orchestration/ to Ray; and no module imports one that imports it
back, directly or round a longer circle (a function-local import hides a circle from Python,
not from a reader).
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "pgservice"

# The ground floor: modules any part may import, which import nothing above them.
GROUND = {"errors", "safe_yaml", "internals"}
# What each part of the package may import of pgservice (besides itself and the ground floor).
ALLOWED = {
    "errors": set(),
    "safe_yaml": set(),
    "internals": set(),
    "engine": set(),
    "strict_json": set(),
    "tracking": {"engine", "strict_json"},
    "studies": {"engine"},
    "reporting": {"engine", "tracking", "strict_json", "studies"},
    "pipeline": {"engine", "tracking", "reporting", "orchestration", "studies"},
    "orchestration": {"engine", "tracking", "strict_json"},
    "paths": {"engine", "tracking"},
    "config_flags": {"engine"},
    "console": {"tracking"},
    "cli": {"engine", "tracking", "reporting", "orchestration", "strict_json", "paths", "config_flags", "console",
            "pipeline", "studies"},
    "__main__": {"cli"},
    "__init__": set(),
}
# Third-party packages only one part may import.
ONLY_IN = {"mlflow": "tracking", "ray": "orchestration"}


def _module_name(path: Path, root: Path) -> str:
    """pgservice/engine/config.py -> pgservice.engine.config; a package's __init__.py -> the package."""
    parts = path.relative_to(root.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def _modules(root: Path) -> dict[str, Path]:
    """The package's modules by name (a planted package in a test gets its own)."""
    return {_module_name(p, root): p for p in sorted(root.rglob("*.py"))}


def _imports(path: Path, root: Path = PACKAGE) -> list[str]:
    """Every module the file imports, anywhere in it: relative imports resolved against the
    file's package, and `from package import name` as the module package.name where name is
    a module of the package (else the package itself, whose attribute it is)."""
    module = _module_name(path, root)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    known = _modules(root)
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            for alias in node.names:
                name = f"{base}.{alias.name}"
                names.append(name if name in known else base)
    return list(dict.fromkeys(names))


def _part(path: Path, root: Path = PACKAGE) -> str:
    rel = path.relative_to(root)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _wrong_imports(path: Path, root: Path = PACKAGE) -> list[str]:
    """The file's imports that run up the layers, or into a library its part may not use."""
    part, wrong = _part(path, root), []
    for name in _imports(path, root):
        top, _, rest = name.partition(".")
        if top == root.name and rest:
            used = rest.split(".")[0]
            if used != part and used not in ALLOWED[part] | GROUND:
                wrong.append(f"{path.name} ({part}) imports {name}")
        elif top in ONLY_IN and part != ONLY_IN[top]:
            wrong.append(f"{path.name} ({part}) imports {name}; only {ONLY_IN[top]}/ may")
    return wrong


def _circles(root: Path = PACKAGE) -> list[list[str]]:
    """The package's import circles: each strongly connected component of the module graph
    with more than one module (Tarjan's algorithm), sorted."""
    modules = _modules(root)
    graph = {m: [n for n in _imports(p, root) if n in modules and n != m] for m, p in modules.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(m: str) -> None:
        index[m] = low[m] = len(index)
        stack.append(m)
        on_stack.add(m)
        for n in graph[m]:
            if n not in index:
                visit(n)
                low[m] = min(low[m], low[n])
            elif n in on_stack:
                low[m] = min(low[m], index[n])
        if low[m] == index[m]:
            component = []
            while True:
                n = stack.pop()
                on_stack.discard(n)
                component.append(n)
                if n == m:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for m in graph:
        if m not in index:
            visit(m)
    return sorted(found)


MODULES = sorted(PACKAGE.rglob("*.py"))


def test_every_module_belongs_to_a_known_part():
    assert {_part(p) for p in MODULES} <= set(ALLOWED)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_run_down_the_layers(path):
    assert _wrong_imports(path) == []


def test_no_import_circles():
    circles = _circles()
    assert not circles, "import circles:\n" + "\n".join(" <-> ".join(c) for c in circles)


MAX_LINES = 300  # issue 31: a module a maintainer can read whole; no exception today


def test_no_module_over_300_lines():
    long = {str(p.relative_to(PACKAGE)): n for p in MODULES if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def _plant(tmp_path: Path, files: dict[str, str]) -> Path:
    """A package named pgservice in tmp_path with these modules (relative paths -> source)."""
    root = tmp_path / "pgservice"
    for rel, text in {"__init__.py": "", **files}.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    return root


def test_the_layer_rule_catches_a_wrong_import(tmp_path):
    """The check itself: an engine module importing tracking (inside a function, relatively,
    or as `from pgservice import x`) or mlflow is found; one importing the engine and the
    ground floor passes."""
    root = _plant(tmp_path, {
        "engine/__init__.py": "", "tracking/__init__.py": "", "tracking/schema.py": "", "errors.py": "",
        "engine/bad.py": "def f():\n    from pgservice.tracking.schema import Tag\n    import mlflow\n",
        "engine/relative.py": "from ..tracking import schema\n",
        "engine/by_package.py": "from pgservice import tracking\n",
        "engine/good.py": "from . import bad\nfrom .bad import f\nfrom pgservice.errors import ConfigError\n",
    })
    engine = root / "engine"
    assert _wrong_imports(engine / "bad.py", root) == [
        "bad.py (engine) imports pgservice.tracking.schema", "bad.py (engine) imports mlflow; only tracking/ may"]
    assert _wrong_imports(engine / "relative.py", root) == ["relative.py (engine) imports pgservice.tracking.schema"]
    assert _wrong_imports(engine / "by_package.py", root) == ["by_package.py (engine) imports pgservice.tracking"]
    assert _imports(engine / "good.py", root) == ["pgservice.engine.bad", "pgservice.errors"]
    assert _wrong_imports(engine / "good.py", root) == []


def test_the_circle_rule_catches_a_circle(tmp_path):
    """The check itself: a circle of three modules, closed by a function-local relative import,
    is found with every module in it, and a second one apart from it; a chain is no circle."""
    root = _plant(tmp_path, {
        "engine/__init__.py": "",
        "engine/a.py": "from pgservice.engine.b import x\n",
        "engine/b.py": "from pgservice.engine import c\nx = 1\n",
        "engine/c.py": "def f():\n    from .a import y\n",
        "engine/d.py": "import pgservice.engine.a\n",
        "p.py": "from pgservice import q\n", "q.py": "def g():\n    import pgservice.p\n",
    })
    assert _circles(root) == [["pgservice.engine.a", "pgservice.engine.b", "pgservice.engine.c"],
                              ["pgservice.p", "pgservice.q"]]
    (root / "engine/c.py").write_text("")
    (root / "q.py").write_text("")
    assert _circles(root) == []


def test_a_sweep_s_driver_does_not_load_torch():
    """What `tune` and `reproduce-ablation` run in the driver (flag and env checks, the sweep
    and pipeline modules, Tune's trainable by reference) loads no torch: a bad flag is refused
    in well under a second, and a sweep's driver does not pay torch's import (~2 s) that only
    its trials need."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "import pgservice.cli, pgservice.orchestration.sweep, pgservice.pipeline, pgservice.orchestration.ablation\n"
        "from pgservice.engine.config import build_config\n"
        "from pgservice.engine.envs import check_env\n"
        "check_env(build_config({}))\n"
        "check_env(build_config({'env': 'Pendulum-v1', 'criterion': -200, 'validation_threshold': -200}))\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=PACKAGE.parent)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]", proc.stdout
