"""How the `pgservice` command leaves (cli/entry.py: run): with main()'s exit status, after every atexit
handler and non-daemon thread (Python's ordinary exit); `pgservice` alone prints its help."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.conftest import REPO

# A bare environment: the package from this checkout, nothing else that could change the exit.
ENV = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}


def _run(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120, env=ENV)


def test_exit_handlers_and_threads_finish_before_the_process_ends(tmp_path):
    code = (
        "import atexit, sys, threading, time\n"
        "from pgservice.cli import entry\n"
        f"out = {str(tmp_path / 'thread.txt')!r}\n"
        "def late():\n"
        "    time.sleep(0.5)\n"
        "    with open(out, 'w') as f:\n"
        "        f.write('written')\n"
        "threading.Thread(target=late).start()\n"
        "atexit.register(lambda: print('handler ran', flush=False))\n"
        "sys.argv = ['pgservice', 'train', '--sigma', '-1']\n"
        "entry.run()\n"
    )
    proc = _run(code, tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().startswith("pgservice train: error: config: sigma"), proc.stderr
    assert proc.stdout.strip() == "handler ran"  # an unflushed print in a handler still reaches stdout
    assert (tmp_path / "thread.txt").read_text() == "written"


def test_an_idle_thread_pool_does_not_keep_the_command_from_ending(tmp_path):
    """A thread pool still alive at the end (MLflow's artifact repositories keep one each,
    its workers idle) is stopped as Python's own exit stops it; its queued work is done first."""
    code = (
        "import concurrent.futures, time\n"
        "from pgservice.cli import entry\n"
        f"out = {str(tmp_path / 'pool.txt')!r}\n"
        "pool = concurrent.futures.ThreadPoolExecutor(2)\n"
        "pool.submit(lambda: None).result()\n"
        "def late():\n"
        "    time.sleep(0.5)\n"
        "    with open(out, 'w') as f:\n"
        "        f.write('written')\n"
        "def work():\n"
        "    pool.submit(late)\n"
        "entry.main = work\n"
        "entry.run()\n"
    )
    proc = _run(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "pool.txt").read_text() == "written"


def test_a_string_exit_and_a_bug_leave_as_python_would(tmp_path):
    proc = _run("import sys\nfrom pgservice.cli import entry\nentry.main = lambda: sys.exit('no way')\nentry.run()\n",
                tmp_path)
    assert (proc.returncode, proc.stderr.strip()) == (1, "no way")
    proc = _run("from pgservice.cli import entry\ndef boom():\n    raise RuntimeError('a bug')\nentry.main = boom\n"
                "entry.run()\n", tmp_path)
    assert proc.returncode == 1 and "Traceback" in proc.stderr and "RuntimeError: a bug" in proc.stderr


def test_pgservice_alone_prints_its_help(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "pgservice"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120, env=ENV)
    assert proc.returncode == 0, proc.stderr
    assert "Usage: python -m pgservice" in proc.stdout and "tune" in proc.stdout and "reproduce-ablation" in proc.stdout
