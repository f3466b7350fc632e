"""Where commands read and write, and every default they fill in, each defined here once.

The defaults: home (PGSERVICE_HOME, else the working directory), Tune's state
(<home>/tune_results), reports (<home>/reports/<experiment>), the tune_configs places
(config_places), a sweep's space file, experiment names, and the trials a local Ray runs at
once. The checks: `--output` files, directories commands create, names that become paths.
Every check here runs before any work starts; a problem is one ConfigError line (exit 2).
"""

from __future__ import annotations

import os
from pathlib import Path

from pgservice.engine.config import REPORT_ENV
from pgservice.engine.presets import configs_dirs
from pgservice.engine.resources import machine_cpus
from pgservice.errors import ConfigError
from pgservice.tracking.store import embedded_root


def home() -> Path:
    """Where commands write by default: PGSERVICE_HOME, else the working directory (the embedded
    MLflow store is its mlruns/, tracking/store.py)."""
    return embedded_root().parent


def storage_dir(storage: Path | None = None) -> Path:
    """Tune's state (--storage): the path given, else <home>/tune_results; absolute."""
    return (storage or home() / "tune_results").expanduser().resolve()


def report_dir(output_dir: Path | None, experiment: str) -> Path:
    """A report's directory (--output-dir): the path given, else <home>/reports/<experiment>; absolute."""
    return (output_dir or home() / "reports" / experiment).expanduser().resolve()


def trials_at_once(address: str | None, max_concurrent: int | None, trials: int) -> int | None:
    """The trials of a study a local Ray runs side by side (one CPU each), what the memory
    checks assume: --max-concurrent, else the machine's CPUs, at most the study's trials; None
    on a cluster (--address), whose machines are not this one. (Tune's own limit, set when the
    sweep runs, is --max-concurrent else the cluster's CPUs: orchestration/sweep.py.)"""
    return None if address else min(max_concurrent or machine_cpus(), trials)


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


def config_places() -> list[Path]:
    """Where a command finds a tune_configs file it reads by default (ablation.yaml, a sweep's
    space): ./tune_configs first, so a user's own copy wins, then presets.configs_dirs()
    ($PGSERVICE_CONFIGS, which the image sets, then the directory beside the package).

    Env presets (tune_configs/envs/, engine/presets.py) differ on purpose: they are read from
    configs_dirs() alone, never from the working directory. TrainConfig fills its fields from
    the env's preset wherever a config is built, in every Ray worker too, and a worker's
    working directory is not the driver's; so every process reads the driver's preset file.
    A file found here is read once, by the command (a sweep saves its space parsed)."""
    return [Path.cwd() / "tune_configs", *configs_dirs()]


def config_file(name: str, flag: str = "--config") -> Path:
    """A tune_configs file, from the first of config_places() that holds it."""
    places = config_places()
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
# (orchestration/spec.py: sweep_name); an MLflow experiment name is a directory under the
# embedded store's artifacts/ and under reports/ (the default --output-dir). Neither may
# reach outside its directory.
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
