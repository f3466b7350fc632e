"""Where commands read and write: tune_configs files, `--output` files, directories they create.

Every check here runs before any work starts; a problem is one ConfigError line (exit 2).
"""

from __future__ import annotations

import os
from pathlib import Path

from pgservice.engine.config import REPORT_ENV, ConfigError

CONFIGS_ENV = "PGSERVICE_CONFIGS"  # the image sets it: where its copy of tune_configs/ is


def output_file(path: Path | None) -> Path | None:
    """An --output file must be writable before any work starts; its absolute path."""
    if path is None:
        return None
    path = path.expanduser().resolve()
    parent = path.parent
    if path.is_dir():
        raise ConfigError(f"output: {path} is a directory")
    if not parent.exists():
        raise ConfigError(f"output: directory {parent} does not exist")
    existed = path.exists()
    try:  # a real open: permission bits alone say nothing for root or a read-only mount
        with open(path, "a"):
            pass
    except OSError as err:
        raise ConfigError(f"output: {path} is not writable ({err.strerror})") from None
    if not existed:
        path.unlink(missing_ok=True)
    return path


def writable_dir(path: Path, flag: str) -> None:
    """A directory the command will write to: created if missing, and writable."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{flag}: cannot create {path} ({err.strerror})") from None
    if not os.access(path, os.W_OK):
        raise ConfigError(f"{flag}: {path} is not writable")


def config_file(name: str, flag: str = "--config") -> Path:
    """A tune_configs file: ./tune_configs, then $PGSERVICE_CONFIGS (the image sets it), then
    the directory beside the package (a source checkout)."""
    places = [Path.cwd() / "tune_configs"]
    if os.environ.get(CONFIGS_ENV):
        places.append(Path(os.environ[CONFIGS_ENV]))
    places.append(Path(__file__).resolve().parents[1] / "tune_configs")
    for c in places:
        if (c / name).exists():
            return c / name
    raise ConfigError(f"{flag}: no {name} in {', '.join(str(c) for c in places)}; pass {flag} FILE")


def default_space_file(algo: str, env: str | None = None) -> Path:
    """The search space `tune` uses without --space: the env's preset where it has one for
    the algorithm (tune_configs/envs/<env>.yaml), else the report's grids for the algorithm."""
    from pgservice.engine.presets import load_preset, preset_file

    if env is not None:
        preset = load_preset(env)
        if preset is not None and preset.get(algo, {}).get("space"):
            return preset_file(env)
    return config_file("reinforce.yaml" if algo == "reinforce" else "actor_critic.yaml", flag="--space")


def default_experiment(command: str, env: str, algo: str | None = None) -> str:
    """`pgservice-<command>[-<env>][-<algo>]`: the env id only where it is not the report's
    (CartPole-v1 keeps pgservice-tune-reinforce and pgservice-train)."""
    from pgservice.engine.presets import registered_id

    parts = ["pgservice", command] + ([registered_id(env)] if env != REPORT_ENV else []) + ([algo] if algo else [])
    return "-".join(parts)


# -- names that become paths -----------------------------------------------------------------
# A sweep or ablation name (--name, --resume) is one directory under --storage
# (orchestration/spec.py: sweep_name); an MLflow experiment name is a directory under the embedded store's artifacts/ and under reports/
# (the default --output-dir). Neither may reach outside its directory.
EXPERIMENT_MAX = 256  # MLflow's experiments.name column


def experiment_name(name: str, flag: str = "--experiment") -> str:
    """An MLflow experiment name: any text, but as a path (the store's artifacts/<name>,
    reports/<name>) it must stay inside: no empty, '.' or '..' part, no leading '/', no
    control characters, valid UTF-8."""
    if not name or not name.strip():
        raise ConfigError(f"{flag}: must not be empty")
    if len(name) > EXPERIMENT_MAX:
        raise ConfigError(f"{flag}: longer than {EXPERIMENT_MAX} characters")
    if any(ord(c) < 32 or ord(c) == 127 or 0xD800 <= ord(c) <= 0xDFFF for c in name):
        raise ConfigError(f"{flag}: {name!r} holds control characters or bytes that are not UTF-8")
    parts = name.split("/")
    if name.startswith("/") or any(p.strip() in ("", ".", "..") for p in parts):
        raise ConfigError(f"{flag}: {name!r} would be a path outside its directory (artifacts/, reports/): "
                          "no empty, '.' or '..' parts and no leading '/'")
    if any(len(p.encode()) > 255 for p in parts):
        raise ConfigError(f"{flag}: a part of {name!r} is longer than a file name may be (255 bytes)")
    return name
