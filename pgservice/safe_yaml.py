"""YAML config files read safely: size, encoding, alias expansion and nesting bounded before a
value is built, every key a name.

On the ground floor, beside pgservice/errors.py (whose ConfigError it raises): `--config`
files and the env presets (engine/), search-space and ablation files (orchestration/) are all
read through it, and none of them has to import another to reach the loader.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from pgservice.errors import ConfigError, short_repr

MAX_FILE_BYTES = 1 << 20  # a config file is a few hundred bytes; more is not a config
MAX_FILE_VALUES = 100_000  # scalars, lists and mappings after aliases are expanded
MAX_FILE_DEPTH = 32  # nesting of lists and mappings


def load_yaml(path: Path, fields: set[str] | None = None) -> dict[str, Any]:
    """Read a YAML mapping, raising ConfigError on a missing, unreadable, oversized, non-UTF-8
    or malformed file, on one whose aliases expand past MAX_FILE_VALUES values or nest past
    MAX_FILE_DEPTH (a YAML "billion laughs"), on a mapping key that is not a string, or (with
    `fields`) on a top-level field outside that set."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FILE_BYTES + 1)
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or type(err).__name__})") from None
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_FILE_BYTES // 1024} KiB: not a config file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{raw[err.start]:02x} at offset {err.start})") from None
    data = _parse_yaml(text, path)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of fields, got {type(data).__name__}")
    _check_keys(data, path, "")
    unknown = sorted(set(data) - fields) if fields is not None else []
    if unknown:
        raise ConfigError(f"{path}: unknown top-level field {unknown[0]!r}")
    return data


def _parse_yaml(text: str, path: Path) -> Any:
    """yaml.safe_load, with the node graph checked before anything is built from it."""
    loader = None
    try:
        loader = yaml.SafeLoader(text)  # the reader checks the characters here already
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, path)
        return loader.construct_document(node)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}: malformed YAML{where}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested deeper than {MAX_FILE_DEPTH} levels") from None
    finally:
        if loader is not None:
            loader.dispose()


def _check_nodes(root: yaml.Node, path: Path) -> None:
    """Count the values the document expands to (an alias counts its whole target again) and
    its depth, without building it; a recursive alias is refused."""
    sizes: dict[int, tuple[int, int]] = {}  # id(node) -> (values, depth), each node counted once
    open_nodes: set[int] = set()

    def visit(node: yaml.Node, level: int) -> tuple[int, int]:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in open_nodes:
            raise ConfigError(f"{path}: a recursive alias (a value that contains itself)")
        if level > MAX_FILE_DEPTH:
            raise ConfigError(f"{path}: nested deeper than {MAX_FILE_DEPTH} levels")
        if isinstance(node, yaml.ScalarNode):
            children: list[yaml.Node] = []
        elif isinstance(node, yaml.SequenceNode):
            children = list(node.value)
        else:
            children = [part for pair in node.value for part in pair]
        open_nodes.add(key)
        count, depth = 1, 0
        for child in children:
            c, d = visit(child, level + 1)
            count, depth = count + c, max(depth, d + 1)
            if count > MAX_FILE_VALUES:
                raise ConfigError(f"{path}: its aliases expand to more than {MAX_FILE_VALUES} values")
        open_nodes.discard(key)
        sizes[key] = (count, depth)
        return count, depth

    visit(root, 0)


def _check_keys(data: Any, path: Path, where: str) -> None:
    """Every mapping key in the file is a name (a string): `1: x` or `null: x` is not a field."""
    if isinstance(data, dict):
        for key, value in data.items():
            if not isinstance(key, str):
                inside = f" in {where}" if where else ""
                raise ConfigError(f"{path}: key {short_repr(key)}{inside} is not a name ({type(key).__name__})")
            _check_keys(value, path, f"{where}.{key}" if where else key)
    elif isinstance(data, list):
        for i, value in enumerate(data):
            _check_keys(value, path, f"{where}[{i}]")


def section(data: dict[str, Any], name: str, path: Path | str) -> dict[str, Any]:
    """A mapping section of a file (`fixed`, `selected`, ...): absent or empty is {}."""
    part = data.get(name)
    if part is None:
        return {}
    if not isinstance(part, dict):
        raise ConfigError(f"{path}: '{name}' must be a mapping (got {type(part).__name__})")
    return part
