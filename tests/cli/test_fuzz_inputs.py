"""Bad input nobody listed: property-based fuzzing (Hypothesis) of the three file kinds and of
every command's flags.

Every generated input is either refused -- exit status 2, one line on stderr naming the
problem, no traceback, within a few seconds, no file written (empty directories aside) and
none outside the places the command may write -- or accepted, and then a short run of it
completes. The generators are built from the schema itself: TrainConfig.model_fields (type,
bounds, Literal choices), the top-level keys of a search space (SPACE_FILE_KEYS, the
distributions) and of an ablation plan (PLAN_FILE_KEYS), and the typer commands' parameters,
so a field or flag added later is fuzzed without editing this file.

Most cases run in this process: `pgservice.cli.main` with sys.argv set, stdout and stderr
encoded as a real process's are (stdout strict UTF-8, stderr backslashreplace). The work
after the boundary is replaced: `run_set` (train), `open_study` (tune, reproduce-ablation)
record what they were given and the test trains the accepted config with the engine itself
(budget capped at CAPPED_BUDGET trajectories: a huge budget is accepted, as it should be,
and only costs time). `report` runs for real against a store populated by one real
`pgservice train`. A handful of cases run through real subprocesses.

CI: a fixed seed (SEED) and fixed example counts (EXAMPLES); `derandomize` is off and the
example database is off, so every run tries the same inputs. The counts and the measured
time are in the README's bad-input row. Every failing example Hypothesis found is kept below
in REGRESSIONS (and runs first, as an explicit case).
"""

from __future__ import annotations

import contextlib
import inspect
import io
import json
import math
import os
import shutil
import sqlite3
import sys
import tempfile
import time
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest
import yaml
from hypothesis import HealthCheck, example, given, seed, settings
from hypothesis import event as hypothesis_event
from hypothesis import strategies as st
from hypothesis.control import currently_in_test_context

from pgservice.engine.config import ALGOS, TrainConfig
from pgservice.engine.config_files import SPACE_FILE_KEYS
from pgservice.orchestration.ablation import PLAN_FILE_KEYS
from pgservice.orchestration.space import DISTRIBUTIONS
from tests.conftest import run_cli

pytestmark = pytest.mark.slow

SEED = 20261215
EXAMPLES = {"train_flags": 120, "train_file": 120, "space_file": 100, "ablation_file": 60, "tune_flags": 80,
            "ablation_flags": 50, "report_flags": 40, "subprocess": 4}
REFUSE_SECONDS = 5.0  # a refusal comes before any work: imports are already done in-process
CAPPED_BUDGET = 200
OK_ENVS = ("CartPole-v1", "CartPole-v0")  # cheap to train (native vector env)
FUZZ = settings(deadline=None, database=None, derandomize=False, print_blob=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                       HealthCheck.data_too_large, HealthCheck.filter_too_much])


def fuzz(name: str):
    """The settings and seed of one fuzz test: EXAMPLES[name] examples from SEED."""
    def wrap(test):
        return seed(SEED)(settings(FUZZ, max_examples=EXAMPLES[name])(test))
    return wrap


# -- values -------------------------------------------------------------------------------------
ODD_TEXT = st.text(alphabet=st.characters(exclude_categories=("Cs",), exclude_characters="\x00"), max_size=12)
PATHLIKE = st.sampled_from(["", ".", "..", "../escape", "../../escape", "a/b", "/", "/tmp", "//", "a/../..",
                            "-", "--", " ", "~", "~/x", "x\\y", "\u202e", "\udcff", "nul\u2400", "CON",
                            "%2e%2e", "a" * 300, "a\nb", "\r", "x\u2028y"])
JUNK = st.one_of(st.sampled_from(["", "abc", "1e3", "0x10", "1,2", "yes", "none", "NaN", "-inf", "[1]", "{}"]),
                 ODD_TEXT, PATHLIKE)
HUGE_INT = st.integers(10**10, 10**40)
HUGE_FLOAT = st.sampled_from([1e300, -1e300, 1.7976931348623157e308, 5e-324])
NONFINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def _bounds(info) -> dict[str, Any]:
    out = {}
    for m in info.metadata:
        for key in ("ge", "gt", "le", "lt"):
            if getattr(m, key, None) is not None:
                out[key] = getattr(m, key)
    return out


def _kind(annotation) -> Any:
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, getattr(__import__("types"), "UnionType", None)) and args:
        annotation = args[0]
    return annotation


def valid_value(name: str) -> st.SearchStrategy:
    """Values the field's own type and bounds allow (sizes small enough to train quickly)."""
    info = TrainConfig.model_fields[name]
    kind = _kind(info.annotation)
    b = _bounds(info)
    if typing.get_origin(kind) is Literal:
        return st.sampled_from(typing.get_args(kind))
    if kind is bool:
        return st.booleans()
    if kind is int:
        lo = b.get("ge", b.get("gt", -1) + 1 if "gt" in b else -50)
        hi = b.get("le", lo + 20)
        return st.integers(lo, min(hi, lo + 20))
    if kind is float:
        lo = b.get("ge", b.get("gt", -1000.0))
        hi = b.get("le", lo + 1000.0)
        return st.floats(lo, hi, allow_nan=False, allow_infinity=False, exclude_min="gt" in b)
    if typing.get_origin(kind) is tuple:
        return st.lists(st.integers(1, 64), min_size=1, max_size=3)
    if kind is str:
        return st.sampled_from(OK_ENVS)
    raise AssertionError(f"no generator for field {name}: {kind}")  # a new kind of field: add it here


def bad_value(name: str) -> st.SearchStrategy:
    """Type confusions, out-of-range numbers, NaN/inf, huge values, odd text, path-like names."""
    info = TrainConfig.model_fields[name]
    kind = _kind(info.annotation)
    b = _bounds(info)
    out = [JUNK, st.sampled_from([[], {}, [1, "x"], {"a": 1}, True, b"\xff\x00"]), NONFINITE, HUGE_FLOAT, HUGE_INT,
           st.integers(-(10**30), -1)]
    for key, step in (("ge", -1), ("gt", 0), ("le", 1), ("lt", 0)):
        if key in b:
            out.append(st.just(b[key] + step * (1 if kind is int else 1e-9) if step else b[key]))
    if typing.get_origin(kind) is tuple:
        out.append(st.lists(st.one_of(st.integers(-3, 0), HUGE_INT, JUNK), min_size=0, max_size=4))
        out.append(st.lists(st.integers(1, 4), min_size=101, max_size=120))
    if kind is str:
        out.append(st.sampled_from(["NoSuchEnv-v9", "Pendulum-v1", "Blackjack-v1", "CartPole", "cartpole-v1",
                                    "os:CartPole-v1", "phys2d/CartPole-v1", "gymnasium/../CartPole-v1"]))
    return st.one_of(*out)


def field_value(name: str) -> st.SearchStrategy:
    return st.one_of(valid_value(name), valid_value(name), bad_value(name))


FIELDS = list(TrainConfig.model_fields)
FIELD_NAMES = st.one_of(st.sampled_from(FIELDS), st.sampled_from(FIELDS), JUNK)


@st.composite
def config_mapping(draw, min_size=0, max_size=6) -> dict[str, Any]:
    names = draw(st.lists(st.sampled_from(FIELDS) if draw(st.integers(0, 3)) else FIELD_NAMES,
                          min_size=min_size, max_size=max_size, unique=True))
    mostly_valid = draw(st.booleans())
    return {n: draw(valid_value(n) if mostly_valid and draw(st.integers(0, 5)) else field_value(n))
            if n in TrainConfig.model_fields else draw(field_value("sigma")) for n in names}


# -- files ----------------------------------------------------------------------------------------
BOMB = "a: &a [x,x,x,x,x,x,x,x,x]\n" + "".join(
    f"{k}: &{k} [{', '.join([f'*{p}'] * 9)}]\n" for p, k in zip("abcdefgh", "bcdefghi")) + "{field}: *i\n"
STRUCTURAL = st.sampled_from([
    "- a list\n- of items\n", "42\n", "'just text'\n", "~\n", "", "---\na: 1\n---\nb: 2\n", BOMB,
    "{field}: &r [*r]\n", "{field}: " + "[" * 200 + "]" * 200 + "\n", "{field}: " + "[" * 20 + "1" + "]" * 20 + "\n",
    "1: 2\n", "null: 1\n", "? [a, b]\n: c\n", "{field}: !!python/object/apply:os.system ['true']\n",
    "{field}: !!binary aGVsbG8=\n", "{field}: 2001-12-14\n", "{field}: !!set {{a, b}}\n", "\t{field}: 1\n",
    "{field}: 1\n{field}: 2\n", "<<: {{{field}: 1}}\n", "{field}: {{grid: [1, 2]}}\n", "\ufeff{field}: 1\n",
])


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def render(data: Any) -> bytes:
    return yaml.safe_dump(_plain(data), allow_unicode=True, sort_keys=False).encode("utf-8")


@st.composite
def file_bytes(draw, mapping: st.SearchStrategy) -> bytes:
    """A YAML mapping of the file's shape, or something that is not one."""
    choice = draw(st.integers(0, 13))
    if choice <= 5 or choice > 9:
        return render(draw(mapping))
    if choice == 6:
        return draw(st.binary(max_size=64))
    if choice == 7:
        text = render(draw(mapping)).decode()
        return text.encode(draw(st.sampled_from(["utf-16", "latin-1", "utf-32"])), errors="replace")
    if choice == 8:
        return draw(ODD_TEXT).encode("utf-8")
    return draw(STRUCTURAL).format(field=draw(st.sampled_from(FIELDS))).encode("utf-8")


@st.composite
def train_file(draw) -> dict[str, Any]:
    if draw(st.booleans()):
        return draw(config_mapping())
    return draw(space_mapping())  # a tune_configs file is a train config too (fixed + selected)


@st.composite
def distribution(draw, name: str) -> Any:
    kind = draw(st.sampled_from(DISTRIBUTIONS) if draw(st.integers(0, 5)) else JUNK)
    value = (valid_value(name) if draw(st.integers(0, 2)) else field_value(name)) if name in TrainConfig.model_fields \
        else JUNK
    if kind == "grid" and draw(st.integers(0, 4)):
        values = draw(st.lists(value, min_size=1, max_size=3))
    elif kind in DISTRIBUTIONS and kind != "grid" and draw(st.integers(0, 4)):
        lo = draw(st.one_of(value, st.floats(-10, 10), st.integers(-10, 10)))
        hi = draw(st.one_of(value, st.floats(-10, 10), st.integers(-10, 10)))
        values = [lo, hi]
    else:
        values = draw(st.one_of(value, st.lists(value, max_size=3), st.just([])))
    spec = {kind: values}
    if not draw(st.integers(0, 9)):
        spec = draw(st.one_of(st.just({}), st.just(values), st.just({**spec, "grid": [1]})))
    return spec


SEARCHABLE = [f for f in FIELDS if f not in ("algo", "seed", "repetitions")]


@st.composite
def valid_space(draw) -> dict[str, Any]:
    """A space the schema allows: fields and grid values valid one by one (combinations may not be)."""
    names = draw(st.lists(st.sampled_from(SEARCHABLE), min_size=1, max_size=2, unique=True))
    return {"algo": draw(st.sampled_from(ALGOS)),
            "fixed": draw(st.dictionaries(st.sampled_from(SEARCHABLE), st.nothing(), max_size=0)),
            "space": {n: {"grid": draw(st.lists(valid_value(n), min_size=1, max_size=2))} for n in names}}


@st.composite
def space_mapping(draw) -> dict[str, Any]:
    if draw(st.integers(0, 2)) == 0:
        return draw(valid_space())
    keys = draw(st.lists(st.sampled_from(sorted(SPACE_FILE_KEYS)), min_size=1, max_size=5, unique=True))
    if draw(st.integers(0, 9)):
        keys = sorted({*keys, "space", "algo"})
    if not draw(st.integers(0, 4)):
        keys.append(draw(JUNK))
    out: dict[str, Any] = {}
    for key in keys:
        if key == "algo":
            out[key] = draw(st.one_of(st.sampled_from(ALGOS), st.sampled_from(ALGOS), JUNK))
        elif key in ("fixed", "selected"):
            out[key] = draw(st.one_of(config_mapping(max_size=4), config_mapping(max_size=4), JUNK,
                                      st.lists(st.integers(), max_size=2)))
        elif key == "space":
            names = draw(st.lists(st.sampled_from([f for f in FIELDS if f not in ("algo", "seed", "repetitions")])
                                  if draw(st.integers(0, 4)) else FIELD_NAMES, min_size=0, max_size=3, unique=True))
            out[key] = {n: draw(distribution(n)) for n in names}
        else:
            out[key] = draw(field_value("sigma"))
    return out


@st.composite
def plan_mapping(draw) -> dict[str, Any]:
    if draw(st.integers(0, 2)) == 0:  # a plan the schema allows, field by field
        names = draw(st.lists(st.sampled_from(["reinforce", "ac-full", "x.1"]), min_size=1, max_size=2, unique=True))
        return {"repetitions": draw(st.integers(1, 3)),
                "variants": {n: {f: draw(valid_value(f)) for f in draw(st.lists(st.sampled_from(SEARCHABLE),
                                                                                max_size=2, unique=True))}
                             for n in names}}
    keys = draw(st.lists(st.sampled_from(sorted(PLAN_FILE_KEYS)), min_size=1, max_size=3, unique=True))
    if draw(st.integers(0, 9)):
        keys = sorted({*keys, "variants"})
    if not draw(st.integers(0, 4)):
        keys.append(draw(JUNK))
    out: dict[str, Any] = {}
    for key in keys:
        if key == "repetitions":
            out[key] = draw(st.one_of(st.integers(1, 3), bad_value("repetitions")))
        elif key == "fixed":
            out[key] = draw(st.one_of(config_mapping(max_size=4), JUNK))
        elif key == "variants":
            names = draw(st.lists(st.sampled_from(["reinforce", "ac-full", "ac-bootstrap"]) if draw(st.integers(0, 3))
                                  else st.one_of(JUNK, PATHLIKE), min_size=0, max_size=3, unique=True))
            out[key] = {n: draw(st.one_of(config_mapping(max_size=3), config_mapping(max_size=3), JUNK))
                        for n in names}
        else:
            out[key] = draw(field_value("sigma"))
    return out


# -- flags of every command, from the typer commands' parameters ---------------------------------------
# Flags whose values would reach the network (DNS, TCP) are drawn from a fixed list.
NETWORK_FLAGS = {"--address": ["127.0.0.1:9", "not a host:port", "ray://127.0.0.1:10001", "host:99999", ":"],
                 "--tracking-uri": ["http://127.0.0.1:9", "bogus://x", "./mlruns", "sqlite:////nonexistent/m.db",
                                    "file:///tmp/x", ""]}
ALWAYS = {"--progress": ["--no-progress"], "--log-models": ["--no-log-models"]}


@dataclass
class Flag:
    name: str  # the parameter's name, e.g. "validation_episodes"
    opt: str  # --validation-episodes
    kind: Any  # bool, int, float, str, Path
    negative: str | None = None  # --no-x for a bool flag


def command_flags(command: str) -> list[Flag]:
    from pgservice.cli import app

    info = next(c for c in app.registered_commands if (c.name or c.callback.__name__) == command)
    fn = info.callback
    hints = dict(typing.get_type_hints(fn)) if command != "train" else {}
    flags = []
    for name, p in inspect.signature(fn).parameters.items():
        decls = list(getattr(p.default, "param_decls", ()) or ())
        kind = _kind(hints.get(name, p.annotation))
        if kind is bool:
            pos, _, neg = (decls[0] if decls else f"--{name.replace('_', '-')}").partition("/")
            flags.append(Flag(name, pos, bool, neg or None))
        else:
            flags.append(Flag(name, decls[0] if decls else f"--{name.replace('_', '-')}", kind))
    return flags


def flag_value(flag: Flag, paths: list[str]) -> st.SearchStrategy:
    if flag.opt in NETWORK_FLAGS:
        return st.sampled_from(NETWORK_FLAGS[flag.opt])
    if flag.name in TrainConfig.model_fields:
        return field_value(flag.name).map(lambda v: ",".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v))
    if flag.kind is int:
        return st.one_of(st.integers(-3, 12), st.integers(-3, 12), HUGE_INT, JUNK).map(str)
    if flag.kind is float:
        return st.one_of(st.floats(-5, 60), NONFINITE, HUGE_FLOAT, JUNK).map(str)
    if flag.kind is Path:
        return st.one_of(st.sampled_from(paths), PATHLIKE)
    return st.one_of(st.from_regex(r"[a-z][a-z0-9._-]{0,12}", fullmatch=True), JUNK, PATHLIKE)


@st.composite
def argv(draw, command: str, paths: list[str], required: dict[str, Any] | None = None,
         small: dict[str, str] | None = None, skip: tuple[str, ...] = ()) -> list[str]:
    """Some of the command's flags with generated values; `required` flags are added unless
    the case sets them (a value, or a strategy drawn from), `small` ones with tiny values
    (accepted runs stay short); bool flags as given."""
    flags = [f for f in command_flags(command) if f.opt not in skip]
    chosen = draw(st.lists(st.sampled_from(flags), max_size=4, unique_by=lambda f: f.opt))
    out: list[str] = []
    for flag in chosen:
        if flag.kind is bool:
            out += draw(st.sampled_from([[flag.opt]] + ([[flag.negative]] if flag.negative else [])
                                        + [[flag.opt, "maybe"]]))
        else:
            out += [flag.opt, draw(flag_value(flag, paths))]
    given = {f.opt for f in chosen}
    for opt, value in {**(required or {}), **(small or {})}.items():
        if opt not in given:
            value = draw(value) if isinstance(value, st.SearchStrategy) else value
            out += [opt, *value] if isinstance(value, list) else [opt, value]
    for opt, value in ALWAYS.items():
        if opt not in given and any(f.opt == opt for f in flags):
            out += value
    if draw(st.integers(0, 19)) == 0:
        out.append(draw(st.sampled_from(["--bogus-flag", "extra-arg", "--", "-x"])))
    return out


# -- running one case -----------------------------------------------------------------------------------
class Accepted(BaseException):
    """Raised by the stand-in for the work after the boundary: the input was accepted."""


@dataclass
class Outcome:
    code: Any
    stdout: str
    stderr: str
    seconds: float
    accepted: dict[str, Any] | None = None
    error: BaseException | None = None


@dataclass
class Home:
    """A scratch PGSERVICE_HOME per case, inside a scratch root that also holds OUTSIDE."""
    root: Path
    home: Path = field(init=False)
    outside: Path = field(init=False)

    def __post_init__(self) -> None:
        self.home = self.root / "home"
        self.outside = self.root / "outside"
        self.home.mkdir()
        self.outside.mkdir()
        (self.home / "existing.yaml").write_text("sigma: 0.1\n")
        (self.home / "adir").mkdir()

    def paths(self) -> list[str]:
        home, outside = getattr(self, "home", "{home}"), getattr(self, "outside", "{outside}")
        return ["existing.yaml", "adir", "missing.yaml", "missing-dir/x.json", "out.json", f"{home}/o.json",
                "../outside/x", f"{outside}/abs", "/proc/pgservice-x", "/dev/null", "/dev/zero",
                "/nonexistent-dir/x", "mlruns", "tune_results"]

    def files(self) -> dict[str, int]:
        return {str(p.relative_to(self.root)): p.stat().st_size
                for p in self.root.rglob("*") if p.is_file() or p.is_symlink()}


def invoke(args: list[str], home: Home, monkeypatch) -> Outcome:
    """pgservice.cli.main in this process, with the work after the boundary recorded and stopped."""
    import pgservice.cli as cli
    import pgservice.orchestration.run_set as run_set_module
    import pgservice.orchestration.sweep as sweep_module

    seen: dict[str, Any] = {}

    def fake_run_set(config, tracking_uri, experiment, **kwargs):
        seen.update(kind="train", config=config, tracking_uri=tracking_uri, experiment=experiment)
        raise Accepted

    def fake_open_study(spec, address):
        seen.update(kind="study", spec=spec)
        raise Accepted

    monkeypatch.setattr(run_set_module, "run_set", fake_run_set)
    monkeypatch.setattr(sweep_module, "open_study", fake_open_study)
    for var in ("MLFLOW_TRACKING_URI", "RAY_ADDRESS", "PGSERVICE_STORAGE", "PGSERVICE_CONFIGS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("PGSERVICE_HOME", str(home.home))
    monkeypatch.chdir(home.home)
    monkeypatch.setattr(sys, "argv", ["pgservice", *args])
    out, err = io.BytesIO(), io.BytesIO()
    stdout = io.TextIOWrapper(out, encoding="utf-8", errors="strict", write_through=True)
    stderr = io.TextIOWrapper(err, encoding="utf-8", errors="backslashreplace", write_through=True)
    started = time.perf_counter()
    code: Any = 0
    error = None
    try:
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            cli.main()
    except SystemExit as exc:
        code = exc.code
    except Accepted:
        code = "accepted"
    except BaseException as exc:  # noqa: BLE001 - a traceback is what the fuzz looks for
        code, error = "raised", exc
    seconds = time.perf_counter() - started
    monkeypatch.undo()
    return Outcome(code, out.getvalue().decode("utf-8", "replace"), err.getvalue().decode("utf-8", "replace"),
                   seconds, seen or None, error)


def short_run(config: TrainConfig) -> None:
    """Train an accepted config with the engine (budget capped), as `pgservice train` would."""
    import torch

    from pgservice.engine.trainer import Trainer

    threads = torch.get_num_threads()
    try:
        results = Trainer(config.model_copy(update={"budget": min(config.budget, CAPPED_BUDGET)})).run()
    finally:
        torch.set_num_threads(threads)
    assert len(results) == config.repetitions
    assert all(r.status in ("solved", "failed") for r in results)


def event(text: str) -> None:
    """Hypothesis's statistics of outcomes (the explicit cases run outside a Hypothesis test)."""
    if currently_in_test_context():
        hypothesis_event(text)


def _what(line: str) -> str:
    """The kind of refusal, for Hypothesis's statistics: the first word after the file or flag."""
    text = line.split(": error: ", 1)[-1]
    for word in ("not UTF-8", "malformed YAML", "aliases", "recursive alias", "nested", "not a name", "mapping",
                 "memory", "CPUs", "finite", "unknown", "sweep name", "experiment", "env", "output", "No such option",
                 "Invalid value", "Got unexpected", "requires an argument"):
        if word.lower() in text.lower():
            return word
    return "other"


def inside(path: Path, root: Path) -> bool:
    return Path(os.path.abspath(path)).is_relative_to(root)


def check(args: list[str], home: Home, outcome: Outcome, before: dict[str, int], command: str) -> None:
    """Refused cleanly, or accepted with every name inside its directory and a short run completing."""
    if outcome.error is not None:
        raise AssertionError(f"{args!r} raised {type(outcome.error).__name__}: {outcome.error}") from outcome.error
    after = home.files()
    new = {k for k in after if k not in before or after[k] != before.get(k)}
    if outcome.code == 2:
        lines = [ln for ln in outcome.stderr.splitlines() if ln.strip()]
        event(f"refused: {_what(lines[0] if lines else '')}")
        assert len(lines) == 1, (args, outcome.stderr)
        assert lines[0].startswith(f"pgservice {command}: error: "), (args, lines[0])
        assert "Traceback" not in outcome.stderr + outcome.stdout, args
        assert outcome.seconds < REFUSE_SECONDS, (args, outcome.seconds)
        assert not new, (args, "a refused input wrote files", sorted(new))
        return
    assert outcome.code == "accepted", (args, outcome.code, outcome.stderr[-2000:])
    event("accepted, trained")
    seen = outcome.accepted
    given_paths = [Path(os.path.abspath(home.home / a)) for a in args]  # a path flag may point anywhere
    for name in new:
        path = home.root / name
        assert inside(path, home.home) or any(inside(path, g) for g in given_paths), (args, name)
    if seen["kind"] == "train":
        from pgservice.tracking.store import artifact_location_for

        location = artifact_location_for(seen["tracking_uri"], seen["experiment"])
        if location is not None:
            assert inside(Path(location.removeprefix("file://")), Path(seen["tracking_uri"][10:]).parent), location
        short_run(seen["config"])
        return
    spec = seen["spec"]
    storage = Path(spec.storage)
    assert inside(storage / spec.name, storage) and (storage / spec.name).resolve().parent == storage
    names = spec.param_names()
    from pgservice.tracking.store import artifact_location_for

    location = artifact_location_for(spec.tracking_uri, spec.experiment)
    if location is not None:
        assert inside(Path(location.removeprefix("file://")), Path(spec.tracking_uri[10:]).parent), location
    if spec.is_ablation:
        assert names == ["variant"]
        short_run(spec.config_for({"variant": next(iter(spec.space.variants))}))
    else:
        short_run(spec.config_for(spec.space.first_point()))


def run_case(args: list[str], monkeypatch, command: str, files: dict[str, bytes] | None = None) -> Outcome:
    root = Path(tempfile.mkdtemp(prefix="pgfuzz-"))
    try:
        home = Home(root)
        args = [a.replace("{home}", str(home.home)).replace("{outside}", str(home.outside)) for a in args]
        for name, data in (files or {}).items():
            (home.home / name).write_bytes(data)
        before = home.files()
        outcome = invoke([command, *args], home, monkeypatch)
        check([command, *args], home, outcome, before, command)
        return outcome
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module", autouse=True)
def warm_imports():
    """Import what the commands import lazily, so a refusal's time is the check's, not an import's."""
    import pgservice.engine.trainer  # noqa: F401
    import pgservice.orchestration.ablation  # noqa: F401
    import pgservice.orchestration.ray_cluster  # noqa: F401
    import pgservice.orchestration.sweep  # noqa: F401
    import pgservice.reporting.report  # noqa: F401
    import pgservice.tracking.store  # noqa: F401
    from pgservice.engine.envs import describe_env

    describe_env("CartPole-v1")


TRAIN_SMALL = {"--budget": "100", "--repetitions": "1", "--validation-episodes": "5"}
TUNE_SMALL = {"--budget": "100", "--repetitions": "1", "--validation-episodes": "5", "--num-samples": "1"}
ABLATION_SMALL = {"--budget": "100", "--repetitions": "1"}
HOME_PATHS = Home.paths(Home.__new__(Home))  # placeholders {home}, {outside}: filled in per case


# -- the fuzz tests -----------------------------------------------------------------------------------
@fuzz("train_flags")
@given(args=argv("train", HOME_PATHS, small=TRAIN_SMALL, skip=("--config",)))
def test_train_flags(args, monkeypatch):
    run_case(args, monkeypatch, "train")


@fuzz("train_file")
@given(data=file_bytes(train_file()), flags=argv("train", HOME_PATHS, skip=("--config",)))
def test_train_config_file(data, flags, monkeypatch):
    # the file's own sizes are what is fuzzed here: no small flags, but the short run caps the budget
    run_case(["--config", "fuzz.yaml", *flags], monkeypatch, "train", {"fuzz.yaml": data})


@fuzz("space_file")
@given(data=file_bytes(space_mapping()), algo=st.sampled_from(ALGOS))
def test_tune_space_file(data, algo, monkeypatch):
    with contextlib.suppress(Exception):  # --algo as the file says, when it says one
        algo = dict(yaml.safe_load(data)).get("algo", algo) if isinstance(dict(yaml.safe_load(data)).get("algo"), str) \
            else algo
    run_case(["--algo", algo, "--space", "fuzz.yaml", *sum(([k, v] for k, v in TUNE_SMALL.items()), []),
              "--no-progress", "--no-log-models"], monkeypatch, "tune", {"fuzz.yaml": data})


@fuzz("ablation_file")
@given(data=file_bytes(plan_mapping()))
def test_ablation_plan_file(data, monkeypatch):
    run_case(["--config", "fuzz.yaml", "--budget", "100", "--no-progress", "--no-log-models"], monkeypatch,
             "reproduce-ablation", {"fuzz.yaml": data})


@fuzz("tune_flags")
@given(args=argv("tune", HOME_PATHS, required={"--algo": "reinforce"}, small=TUNE_SMALL))
def test_tune_flags(args, monkeypatch):
    run_case(args, monkeypatch, "tune")


@fuzz("ablation_flags")
@given(args=argv("reproduce-ablation", HOME_PATHS, small=ABLATION_SMALL))
def test_ablation_flags(args, monkeypatch):
    run_case(args, monkeypatch, "reproduce-ablation")


# -- report: the real command against a populated store ----------------------------------------------------
SWEEP_EXPERIMENT = "populated-sweep"


@pytest.fixture(scope="module")
def populated(tmp_path_factory) -> Path:
    """A store with a train run (experiment `populated`: nothing to report on) and a one-trial
    sweep (SWEEP_EXPERIMENT: a report is built)."""
    home = tmp_path_factory.mktemp("populated")
    proc = run_cli(["train", "--repetitions", "1", "--budget", "100", "--no-progress", "--no-log-models",
                    "--experiment", "populated"], home)
    assert proc.returncode == 0, proc.stderr[-3000:]
    proc = run_cli(["tune", "--algo", "reinforce", "--num-samples", "1", "--repetitions", "1", "--budget", "100",
                    "--validation-episodes", "5", "--no-progress", "--no-log-models", "--name", "p",
                    "--experiment", SWEEP_EXPERIMENT], home, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return home


REPORT_EXPERIMENTS = st.sampled_from(["populated", "populated", SWEEP_EXPERIMENT])
ACCEPTED_REPORT = ["--experiment", SWEEP_EXPERIMENT, "--output-dir", "out"]


def copy_store(src: Path, dst: Path) -> None:
    """src's files at dst, as a store of its own: MLflow keeps each experiment's and run's
    artifact location as an absolute URI, so the copy's are pointed into the copy (else a
    report accepted in the copy logs its files into src)."""
    shutil.copytree(src, dst)
    con = sqlite3.connect(dst / "mlruns" / "mlflow.db")
    try:
        with con:
            for table, column in (("experiments", "artifact_location"), ("runs", "artifact_uri")):
                con.execute(f'update "{table}" set "{column}" = replace("{column}", ?, ?)', (str(src), str(dst)))
    finally:
        con.close()


def last_value(args: list[str], opt: str) -> str | None:
    values = [args[i + 1] for i, a in enumerate(args[:-1]) if a == opt]
    return values[-1] if values else None


@fuzz("report_flags")
@example(args=["--run-id", "\r", "--experiment", "populated"])  # found by Hypothesis: a two-line message
@example(args=ACCEPTED_REPORT)  # the accepted path runs whatever Hypothesis draws
@given(args=argv("report", ["reports", "out", "../outside/r", "/proc/pgservice-r"],
                 required={"--experiment": REPORT_EXPERIMENTS}))
def test_report_flags(args, populated, monkeypatch, tmp_path_factory):
    from tests.cli.test_bad_input import snapshot

    before = snapshot(populated)
    root = Path(tempfile.mkdtemp(prefix="pgfuzz-"))
    try:
        home = Home(root)
        shutil.rmtree(home.home)
        copy_store(populated, home.home)
        files = home.files()
        stored = snapshot(home.home)
        outcome = invoke(["report", *args], home, monkeypatch)
        if outcome.error is not None:
            raise AssertionError(f"{args!r} raised {type(outcome.error).__name__}: {outcome.error}")
        after = home.files()
        changed = sorted(k for k in after if after[k] != files.get(k) and "mlflow.db" not in k)
        experiment = last_value(args, "--experiment")
        if args == ACCEPTED_REPORT:
            assert outcome.code == 0, (args, outcome.code, outcome.stderr[-2000:])
        if outcome.code == 0:  # accepted: the sweep's report, where --output-dir (or reports/<experiment>/) says
            event("accepted, reported")
            assert experiment == SWEEP_EXPERIMENT, (args, "a train run is neither a sweep nor an ablation")
            given = last_value(args, "--output-dir")
            out_dir = Path(os.path.abspath(home.home / given)) if given else home.home / "reports" / experiment
            sweep = json.loads((out_dir / "sweep.json").read_text())
            assert len(sweep["sets"]) == 1 and "Tables 2-3" in (out_dir / "report.md").read_text()
            for name in changed:  # the report, and its copy logged to the sweep's run
                assert inside(root / name, out_dir) or inside(root / name, home.home / "mlruns"), (args, name)
            assert "Traceback" not in outcome.stderr + outcome.stdout, args
        else:
            lines = [ln for ln in outcome.stderr.splitlines() if ln.strip()]
            event(f"refused: {_what(lines[0] if lines else '')}")
            assert outcome.code == 2 and len(lines) == 1, (args, outcome.code, outcome.stderr[-2000:])
            assert lines[0].startswith("pgservice report: error: ") and "Traceback" not in outcome.stderr, lines
            assert outcome.seconds < REFUSE_SECONDS + 10, (args, outcome.seconds)  # MLflow opens its store
            assert not changed, (args, changed)
            assert snapshot(home.home) == stored, (args, "a refused report changed the store")
    finally:
        shutil.rmtree(root, ignore_errors=True)
    assert snapshot(populated) == before


# -- a handful through real processes ------------------------------------------------------------------------
@fuzz("subprocess")
@given(data=file_bytes(config_mapping(max_size=4)),
       flags=argv("train", HOME_PATHS, small=TRAIN_SMALL, skip=("--config", "--output", "--tracking-uri")))
def test_train_in_a_real_process(data, flags):
    root = Path(tempfile.mkdtemp(prefix="pgfuzz-"))
    try:
        home = Home(root)
        (home.home / "fuzz.yaml").write_bytes(data)
        flags = [a.replace("{home}", str(home.home)).replace("{outside}", str(home.outside)) for a in flags]
        before = home.files()
        started = time.perf_counter()
        proc = run_cli(["train", "--config", "fuzz.yaml", *flags], home.home, timeout=300)
        seconds = time.perf_counter() - started
        assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr[-3000:]
        new = {k for k in home.files() if k not in before}
        if proc.returncode == 2:
            lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
            assert len(lines) == 1 and lines[0].startswith("pgservice train: error: "), proc.stderr
            assert seconds < 30, seconds  # the interpreter and its imports: ~3-5 s here
            assert not new, sorted(new)
        else:
            assert proc.returncode == 0, proc.stderr[-3000:]
            assert all(k.startswith("home/") for k in new), sorted(new)
            assert (home.home / "mlruns" / "mlflow.db").exists()
    finally:
        shutil.rmtree(root, ignore_errors=True)


# -- explicit regression cases: every failing example Hypothesis found ------------------------------------
REGRESSIONS: list[tuple[str, list[str], dict[str, bytes]]] = [
    # a NUL byte: yaml's reader refuses it when the loader is made, before parsing (was a traceback)
    ("train", ["--config", "fuzz.yaml", "--no-progress"], {"fuzz.yaml": b"\x00"}),
]
# test_report_flags keeps its own as @example: a carriage return in --run-id made the message
# quoting it two lines (main now joins every message into one).


@pytest.mark.parametrize("command,args,files", REGRESSIONS, ids=[" ".join(r[1])[:60] for r in REGRESSIONS])
def test_regression(command, args, files, monkeypatch):
    run_case(args, monkeypatch, command, files)


# The classes of issue 17, one case each (found by hand before the fuzz ran): each must be
# refused, with this text in its one line.
ISSUE_17 = [
    ("train", ["--config", "fuzz.yaml"], b"sigma: \xff\xfe\n", "not UTF-8"),
    ("train", ["--config", "fuzz.yaml"], BOMB.format(field="sigma").encode(), "aliases expand"),
    ("train", ["--config", "fuzz.yaml"], b"sigma: &a [*a]\n", "recursive alias"),
    ("train", ["--config", "fuzz.yaml"], b"sigma: " + b"[" * 300 + b"]" * 300 + b"\n", "nested"),
    ("train", ["--config", "fuzz.yaml"], b"1: 2\nsigma: 0.1\n", "not a name"),
    ("train", ["--config", "fuzz.yaml"], b"fixed: 0\nspace: {}\n", "'fixed' must be a mapping"),
    ("train", ["--config", "/dev/zero"], None, "larger than"),
    ("train", ["--config", "fuzz.yaml"], b"validation_threshold: .nan\n", "validation_threshold"),
    ("train", ["--lr-actor", "inf"], None, "lr_actor"),
    ("train", ["--hidden", "0"], None, "hidden"),
    ("train", ["--hidden", "-3,64"], None, "hidden"),
    ("train", ["--hidden", ","], None, "hidden"),
    ("train", ["--hidden", "99999999999999999999"], None, "memory"),
    ("train", ["--repetitions", "1000000000"], None, "repetitions"),
    ("train", ["--validation-episodes", "1000000000000"], None, "validation_episodes"),
    ("train", ["--threads", "100000"], None, "CPUs"),
    ("train", ["--seed", "18446744073709551615"], None, "seed"),
    ("train", ["--seed", "4294967295", "--repetitions", "2"], None, "seed"),
    ("train", ["--experiment", ""], None, "--experiment: must not be empty"),
    ("train", ["--experiment", "../../escape"], None, "outside"),
    ("train", ["--experiment", "{outside}"], None, "outside"),
    ("tune", ["--algo", "reinforce", "--name", "../escape"], None, "--name"),
    ("tune", ["--algo", "reinforce", "--name", "{outside}/abs"], None, "--name"),
    ("tune", ["--algo", "reinforce", "--name", ""], None, "--name: must not be empty"),
    ("tune", ["--algo", "reinforce", "--experiment", ""], None, "--experiment: must not be empty"),
    ("tune", ["--algo", "reinforce", "--resume", "../escape"], None, "--resume"),
    ("tune", ["--algo", "reinforce", "--validation-episodes", "10000000000"], None, "validation_episodes"),
    ("tune", ["--algo", "reinforce", "--repetitions", "1", "--confirm", "10000000000"], None, "--confirm"),
    ("tune", ["--algo", "reinforce", "--space", "fuzz.yaml"],
     b"algo: reinforce\nspace: {update_every: {uniform: [1, 20]}}\n", "not a float field"),
    ("tune", ["--algo", "reinforce", "--space", "fuzz.yaml"],
     b"algo: reinforce\nspace: {criterion_window: {randint: [1, 100000000000000000000000]}}\n", "64 bits"),
    ("tune", ["--algo", "reinforce", "--space", "fuzz.yaml"],
     b"algo: reinforce\nspace: {env: {grid: [CartPole-v1, NoSuchEnv-v0]}}\n", "NoSuchEnv-v0"),
    ("tune", ["--algo", "reinforce", "--space", "fuzz.yaml"],
     b"algo: reinforce\nspace: {hidden: {grid: [[64], [1000000000000]]}}\n", "hidden"),
    ("reproduce-ablation", ["--name", "a/b"], None, "--name"),
    ("reproduce-ablation", ["--experiment", "../../escape"], None, "outside"),
    ("reproduce-ablation", ["--config", "fuzz.yaml"], b"repetitions: true\nvariants: {a: {}}\n", "repetitions"),
    ("reproduce-ablation", ["--config", "fuzz.yaml"], b"variants: {../x: {}}\n", "variant name"),
    ("reproduce-ablation", ["--config", "fuzz.yaml"],
     b"variants: {a: {}, b: {env: NoSuchEnv-v0}}\n", "NoSuchEnv-v0"),
    ("reproduce-ablation", ["--config", "fuzz.yaml"],
     b"fixed: {validation_episodes: 10000000000}\nvariants: {a: {}}\n", "validation_episodes"),
    ("report", ["--experiment", "../../escape"], None, "outside"),
    ("report", ["--experiment", ""], None, "--experiment: must not be empty"),
]


@pytest.mark.parametrize("command,args,data,needle", ISSUE_17, ids=[f"{c[0]} {' '.join(c[1])}"[:70] for c in ISSUE_17])
def test_issue_17_classes(command, args, data, needle, monkeypatch):
    outcome = run_case(args, monkeypatch, command, {"fuzz.yaml": data} if data is not None else None)
    assert outcome.code == 2, (args, outcome.code)
    assert needle.lower() in outcome.stderr.lower(), outcome.stderr


def test_generators_cover_every_field_and_flag():
    """The schema drives the generators: every TrainConfig field has a value generator, and
    every command's flags are found from its parameters: exactly the options its command line
    takes (click's, through typer's public get_command), each bool with its --no- form."""
    import typer

    from pgservice.cli import app

    for name in TrainConfig.model_fields:
        valid_value(name), bad_value(name)
    group = typer.main.get_command(app)
    for command in ("train", "tune", "reproduce-ablation", "report"):
        flags = command_flags(command)
        options = [p for p in group.commands[command].params if p.param_type_name == "option"]
        assert sorted(f.opt for f in flags) == sorted(p.opts[0] for p in options), command
        assert sorted(f.negative for f in flags if f.negative) == sorted(o for p in options for o in p.secondary_opts)
        assert "--experiment" in {f.opt for f in flags}, command
    assert {f.name for f in command_flags("train")} >= set(TrainConfig.model_fields)


def test_tune_in_a_real_process_writes_only_where_the_readme_says(tmp_path):
    """One accepted sweep end to end, with names that are legal but unusual, in a scratch
    $HOME: every file it leaves is under PGSERVICE_HOME (the store, --storage, --output), Ray's
    token directory ~/.ray or matplotlib's font cache ~/.cache/matplotlib (Ray's session
    directory is /tmp/ray, outside this check)."""
    home, user = tmp_path / "home", tmp_path / "user"
    home.mkdir()
    user.mkdir()
    (home / "space.yaml").write_text("algo: reinforce\nfixed: {criterion: 10.0, criterion_window: 5}\n"
                                     "space: {sigma: {grid: [0.05]}, hidden: {grid: [[8]]}}\n")
    proc = run_cli(["tune", "--algo", "reinforce", "--space", "space.yaml", "--num-samples", "1", "--repetitions", "1",
                    "--budget", "100", "--validation-episodes", "5", "--name", "fz.1_a-B", "--experiment",
                    "team/fuzz x", "--no-progress", "--no-log-models", "--output", "out.json"], home, timeout=600,
                   env={"HOME": str(user)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (home / "tune_results" / "fz.1_a-B" / "pgservice_sweep.json").exists()
    assert (home / "mlruns" / "artifacts" / "team" / "fuzz x").is_dir()
    allowed = (".ray", ".cache/matplotlib")  # Ray's token directory, matplotlib's font cache
    stray = sorted(str(p.relative_to(tmp_path)) for p in user.rglob("*")
                   if p.is_file() and not str(p.relative_to(user)).startswith(allowed))
    assert not stray, stray
