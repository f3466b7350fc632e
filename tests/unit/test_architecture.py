"""The layers of the package, checked on its source: which way imports run (README: Architecture).

Every import is counted, at module level or inside a function: the engine imports nothing of
pgservice outside it, tracking imports no orchestration, only tracking/ talks to MLflow and
only orchestration/ to Ray.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[2] / "pgservice"

# What each part of the package may import of pgservice (besides itself).
ALLOWED = {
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


def _part(path: Path) -> str:
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.append(node.module)
    return names


MODULES = sorted(PACKAGE.rglob("*.py"))


def test_every_module_belongs_to_a_known_part():
    assert {_part(p) for p in MODULES} <= set(ALLOWED)


@pytest.mark.parametrize("path", MODULES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_run_down_the_layers(path):
    part = _part(path)
    for name in _imports(path):
        top, _, rest = name.partition(".")
        if top == "pgservice" and rest:
            used = rest.split(".")[0]
            assert used == part or used in ALLOWED[part], f"{path.name} ({part}) imports {name}"
        elif top in ONLY_IN:
            assert part == ONLY_IN[top], f"{path.name} ({part}) imports {name}; only {ONLY_IN[top]}/ may"


def test_the_rule_catches_a_wrong_import(tmp_path):
    """The check itself: an engine module importing tracking is found."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from pgservice.tracking.schema import Tag\n    import mlflow\n")
    assert _imports(bad) == ["pgservice.tracking.schema", "mlflow"]
    assert "tracking" not in ALLOWED["engine"] and ONLY_IN["mlflow"] != "engine"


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
