"""Tune's storage for a sweep (orchestration/tune_storage.py): a write killed half-way leaves
the old file whole; a copy of the experiment state that does not parse is dropped; a resume
refuses state files it cannot read, naming them, and changes nothing then.

A real process is killed (SIGKILL) in the middle of a write through the filesystem; copies
go through pyarrow's own `copy_files`, as Tune's syncer makes them.
"""

import gc
import os
import pickle
import signal
import subprocess
import sys

import pyarrow.fs as pafs
import pytest
import ray.cloudpickle as cloudpickle

from pgservice.errors import ConfigError
from pgservice.orchestration.tune_storage import TMP_MARK, check_saved_state, storage_filesystem

# Writes `old` then, through the storage filesystem, starts a new version and is killed in it.
_KILLED_WRITER = """
import os, sys, time
from pgservice.orchestration.tune_storage import storage_filesystem
fs = storage_filesystem()
with fs.open_output_stream(sys.argv[1]) as out:
    out.write(b"new-" * 1000)
    out.flush()
    print("writing", flush=True)
    time.sleep(60)
"""


def test_a_writer_killed_in_the_middle_leaves_the_old_file_whole(tmp_path):
    target = tmp_path / "searcher-state-x.pkl"
    target.write_bytes(b"old")
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(target)], stdout=subprocess.PIPE)
    assert proc.stdout.readline() == b"writing\n"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert target.read_bytes() == b"old"
    (leftover,) = [p for p in tmp_path.iterdir() if TMP_MARK in p.name]  # the new version, never renamed
    assert leftover.name.startswith(".")  # hidden: no pattern of Tune's (or a user's `*`) takes it


def test_a_copy_through_pyarrow_replaces_each_file_whole(tmp_path):
    src, dst = tmp_path / "src", tmp_path / "dst"
    (src / "trial").mkdir(parents=True)
    (src / "trial" / "big.bin").write_bytes(os.urandom(3 << 20))
    (src / "experiment_state-1.json").write_text('{"trial_data": []}')
    pafs.copy_files(str(src), str(dst), destination_filesystem=storage_filesystem())
    assert (dst / "trial" / "big.bin").read_bytes() == (src / "trial" / "big.bin").read_bytes()
    assert (dst / "experiment_state-1.json").read_text() == '{"trial_data": []}'
    assert not [p for p in dst.rglob("*") if TMP_MARK in p.name]


def test_a_copy_over_an_existing_file_puts_a_new_file_in_its_place(tmp_path):
    """Replaced by a rename (a new inode), not rewritten in place as pyarrow's own local
    filesystem does (that one truncates the old file first)."""
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    dst.mkdir()
    (src / "searcher-state-1.pkl").write_bytes(b"new")
    (dst / "searcher-state-1.pkl").write_bytes(b"old")
    inode = (dst / "searcher-state-1.pkl").stat().st_ino
    pafs.copy_files(str(src), str(dst), destination_filesystem=storage_filesystem())
    assert (dst / "searcher-state-1.pkl").read_bytes() == b"new"
    assert (dst / "searcher-state-1.pkl").stat().st_ino != inode


def test_a_stream_dropped_without_its_close_leaves_the_old_file(tmp_path):
    """pyarrow drops an output stream unclosed when a copy fails; that write never lands."""
    target = tmp_path / "searcher-state-1.pkl"  # (not a JSON state: no check on its content)
    target.write_bytes(b"old")
    out = storage_filesystem().open_output_stream(str(target))
    out.write(b"new, cut")
    del out
    gc.collect()
    assert target.read_bytes() == b"old"
    assert not [p for p in tmp_path.iterdir() if TMP_MARK in p.name]


def test_a_copy_file_whose_source_fails_leaves_the_old_file(tmp_path):
    fs = storage_filesystem()
    (tmp_path / "state.pkl").write_bytes(b"old")
    with pytest.raises(FileNotFoundError):
        fs.copy_file(str(tmp_path / "missing.pkl"), str(tmp_path / "state.pkl"))
    assert (tmp_path / "state.pkl").read_bytes() == b"old"
    fs.copy_file(str(tmp_path / "state.pkl"), str(tmp_path / "copy.pkl"))
    assert (tmp_path / "copy.pkl").read_bytes() == b"old"
    assert not [p for p in tmp_path.iterdir() if TMP_MARK in p.name]


def test_files_are_read_as_stored_whatever_their_name(tmp_path):
    """The handler guesses no decompression from a .gz name: what a caller asks of pyarrow's
    wrapper (as of its own local filesystem: compression='detect' by default) is done once."""
    (tmp_path / "raw.gz").write_bytes(b"not gzip at all")
    with storage_filesystem().open_input_stream(str(tmp_path / "raw.gz"), compression=None) as f:
        assert f.read() == b"not gzip at all"


def test_a_copy_of_the_experiment_state_caught_half_rewritten_is_dropped(tmp_path):
    """Tune rewrites its staging experiment state in place; a copy overlapping that is not JSON."""
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    dst.mkdir()  # (pyarrow's copy, like its local filesystem, makes subdirectories only)
    (src / "experiment_state-1.json").write_text('{"trial_data": [1]}')
    (src / "result.json").write_text('{"a": 1}\n{"a": 2}\n')  # JSON lines: not checked, copied
    fs = storage_filesystem()
    pafs.copy_files(str(src), str(dst), destination_filesystem=fs)
    (src / "experiment_state-1.json").write_text('{"trial_data": [1, 2')
    (src / "result.json").write_text('{"a": 1}\n{"a": 2}\n{"a"')
    pafs.copy_files(str(src), str(dst), destination_filesystem=fs)
    assert (dst / "experiment_state-1.json").read_text() == '{"trial_data": [1]}'  # the complete one kept
    assert (dst / "result.json").read_text().endswith('{"a"')
    assert not [p for p in dst.iterdir() if TMP_MARK in p.name]


def test_the_filesystem_pickles_to_the_trials_processes():
    fs = storage_filesystem()
    again = pickle.loads(pickle.dumps(fs))
    assert again == fs and again.type_name == fs.type_name


def _saved_sweep(d):
    d.mkdir()
    (d / "experiment_state-2026-12-17_10-00-00.json").write_text('{"trial_data": [], "runner_data": {}}')
    for name in ("basic-variant-state-2026-12-17_10-00-00.json", "callback-states-2026-12-17_10-00-00.pkl"):
        with open(d / name, "wb") as f:
            cloudpickle.dump({"counter": 3, "name": name}, f)
    (d / f".searcher-state-x.pkl{TMP_MARK}0a1b").write_bytes(b"half")  # a killed writer's leftover
    return d


def test_a_readable_state_passes_and_leftovers_of_killed_writers_go(tmp_path):
    d = _saved_sweep(tmp_path / "sweep")
    check_saved_state(d)
    assert sorted(p.name for p in d.iterdir()) == [
        "basic-variant-state-2026-12-17_10-00-00.json", "callback-states-2026-12-17_10-00-00.pkl",
        "experiment_state-2026-12-17_10-00-00.json"]


@pytest.mark.parametrize("name", ["experiment_state-2026-12-17_10-00-00.json",
                                  "basic-variant-state-2026-12-17_10-00-00.json",
                                  "callback-states-2026-12-17_10-00-00.pkl"])
def test_a_state_file_cut_short_is_refused_by_name_and_nothing_changes(tmp_path, name):
    d = _saved_sweep(tmp_path / "sweep")
    path = d / name
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in d.iterdir()}
    with pytest.raises(ConfigError, match=f"cannot be restored: {path} is cut short or corrupt"):
        check_saved_state(d)
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in d.iterdir()} == before


def test_an_optuna_sweep_without_optunas_own_state_is_refused(tmp_path):
    """Optuna's wrapper state (search_gen_state) copied, the study's (searcher-state) not."""
    d = _saved_sweep(tmp_path / "sweep")
    (d / "basic-variant-state-2026-12-17_10-00-00.json").rename(d / "search_gen_state-2026-12-17_10-00-00.json")
    with pytest.raises(ConfigError, match="the searcher's state is missing"):
        check_saved_state(d)
    with open(d / "searcher-state-2026-12-17_10-00-00.pkl", "wb") as f:
        cloudpickle.dump({"study": "..."}, f)
    check_saved_state(d)


def test_only_the_newest_state_of_each_kind_is_read(tmp_path):
    """Tune reads the newest session's files; an older session's broken file is not in the way."""
    d = _saved_sweep(tmp_path / "sweep")
    (d / "basic-variant-state-2026-12-16_09-00-00.json").write_bytes(b"\x80\x05cut")
    check_saved_state(d)


def test_a_sweep_whose_searcher_state_never_reached_storage_is_refused(tmp_path):
    """Killed within its first snapshot: the experiment state copied, the searcher's not yet."""
    d = _saved_sweep(tmp_path / "sweep")
    (d / "basic-variant-state-2026-12-17_10-00-00.json").unlink()
    with pytest.raises(ConfigError, match="the searcher's state is missing"):
        check_saved_state(d)
