"""Bad input to `pgservice tune`: one line, exit status 2, before any work."""

import pytest

from tests.cli.test_bad_input import check_one_line_exit_2
from tests.conftest import run_cli

CASES = [
    (["--algo", "ppo"], "algo"),
    (["--algo", "reinforce", "--search", "grid"], "search"),
    (["--algo", "reinforce", "--num-samples", "-1"], "num-samples"),
    (["--algo", "reinforce", "--num-samples", "0"], "num-samples"),
    (["--algo", "reinforce", "--tracking-uri", "http://127.0.0.1:9"], "unreachable"),
    (["--algo", "reinforce", "--address", "127.0.0.1:9"], "unreachable"),
    (["--algo", "reinforce", "--resume", "no-such-sweep"], "no-such-sweep"),
    (["--algo", "reinforce", "--budget", "10"], "budget"),
    (["--algo", "reinforce", "--space", "missing.yaml"], "missing.yaml"),
    (["--algo", "reinforce", "--confirm", "-2"], "confirm"),
]

SPACES = [
    ("algo: reinforce\nspace: {}\n", "empty"),
    ("algo: reinforce\n", "empty"),
    ("algo: reinforce\nspace: {sigma: {grid: []}}\n", "non-empty"),
    ("algo: reinforce\nspace: {sigma: {normal: [0, 1]}}\n", "distribution"),
    ("algo: reinforce\nspace: {sigmaa: {grid: [0.1]}}\n", "sigmaa"),
    ("algo: reinforce\nspace: {sigma: {grid: [-0.1, 0.1]}}\n", "sigma"),
    ("algo: reinforce\nspace: {gamma: {uniform: [1.0, 0.9]}}\n", "low must be below high"),
    ("algo: reinforce\nspace: {sigma: {loguniform: [0, 0.1]}}\n", "loguniform"),
    ("algo: actor-critic\nspace: {sigma: {grid: [0.1]}}\n", "algo"),
    ("algo: reinforce\nspace: [unclosed\n", "malformed"),
    ("algo: reinforce\nfixed: {bogus: 1}\nspace: {sigma: {grid: [0.1]}}\n", "bogus"),
]


@pytest.mark.parametrize("args,needle", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_tune_flags(args, needle, tmp_path):
    proc = run_cli(["tune", *args, "--no-progress"], tmp_path, timeout=120)
    check_one_line_exit_2(proc, needle, tmp_path)
    assert not (tmp_path / "tune_results").exists() or not any((tmp_path / "tune_results").iterdir())


@pytest.mark.parametrize("text,needle", SPACES, ids=[c[1] for c in SPACES])
def test_bad_spaces(text, needle, tmp_path):
    f = tmp_path / "space.yaml"
    f.write_text(text)
    proc = run_cli(["tune", "--algo", "reinforce", "--space", str(f), "--no-progress"], tmp_path, timeout=120)
    check_one_line_exit_2(proc, needle, tmp_path)
