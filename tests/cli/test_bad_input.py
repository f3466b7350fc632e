"""Bad input to `pgservice train`: one line naming the problem, exit 2, nothing written."""

import pytest

from tests.conftest import run_cli

CASES = [
    (["--algo", "ppo"], "algo"),
    (["--sigma", "-1"], "sigma"),
    (["--sigma", "abc"], "sigma"),
    (["--gamma", "1.5"], "gamma"),
    (["--update-every", "0"], "update_every"),
    (["--depth", "0", "--algo", "actor-critic"], "depth"),
    (["--budget", "50"], "budget"),
    (["--repetitions", "0"], "repetitions"),
    (["--env", "NoSuchEnv-v9"], "NoSuchEnv-v9"),
    (["--env", "Pendulum-v1"], "Box action space"),
    (["--bogus-flag"], "bogus"),
    (["--output", "/nonexistent-dir/out.json"], "output"),
    (["--tracking-uri", "http://127.0.0.1:9/"], "unreachable"),
    (["--tracking-uri", "./mlruns"], "tracking-uri"),
    (["--config", "missing.yaml"], "missing.yaml"),
]

YAML_CASES = [
    ("algo: [unclosed\n", "malformed YAML"),
    ("sigmaa: 0.1\n", "sigmaa"),
    ("sigma: fast\n", "sigma"),
    ("- a list\n", "mapping"),
    ("algo: actor-critic\nupdate_every: 0\n", "update_every"),
    ("fixed: {budget: 10}\n", "budget"),
    ("space: {}\nwhatever: 1\n", "whatever"),
]


def check_one_line_exit_2(proc, needle, cwd):
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    assert needle.lower() in lines[0].lower(), lines[0]
    assert not (cwd / "mlruns" / "mlflow.db").exists(), "bad input must not touch the store"


@pytest.mark.parametrize("args,needle", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_flags(args, needle, tmp_path):
    proc = run_cli(["train", *args, "--no-progress"], tmp_path, timeout=120)
    check_one_line_exit_2(proc, needle, tmp_path)


@pytest.mark.parametrize("text,needle", YAML_CASES, ids=[c[1] for c in YAML_CASES])
def test_bad_yaml(text, needle, tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    proc = run_cli(["train", "--config", str(f), "--no-progress"], tmp_path, timeout=120)
    check_one_line_exit_2(proc, needle, tmp_path)
