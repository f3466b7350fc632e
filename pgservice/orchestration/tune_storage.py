"""Tune's storage for a sweep: files replaced whole, and the saved state checked before a resume.

Tune's driver writes its experiment state, the searcher's and the callbacks' states to a
local staging directory and copies them to the storage path in a background thread; trials
copy their checkpoints there too. A copy is not atomic: a driver killed in the middle of one
leaves a truncated file in storage, and the resume that reads it fails. (Tune then logs
"Failed to restore the run state" and starts the experiment over, which is worse.) The
staging copy of the experiment state is also rewritten in place, so a copy that overlaps
the rewrite takes half of it.

`storage_filesystem()` is the local filesystem with whole-file writes: each file is written
under a hidden temporary name and renamed over the old one on close, so a file in storage is
always the old one or the new one, complete. A new copy of the experiment state that does
not parse is dropped, and the old one kept. (Not fsynced: a kill leaves the page cache to the
kernel; a power loss is not covered.)

`check_saved_state()` reads the newest of each state file before a resume, as Tune will: one
that cannot be read, or a searcher state that is missing, is a ConfigError naming it, before
anything is changed. Where Tune still fails to restore, `no_restart_on_a_failed_restore()`
turns its fallback (start over) into an error.
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NoReturn

import pyarrow.fs as pafs

from pgservice.errors import ConfigError, one_line
from pgservice.orchestration.ray_internals import Use, restore_guard

log = logging.getLogger(__name__)
TMP_MARK = ".pgservice-tmp-"
# Tune's experiment state: one JSON document, rewritten in place in staging. (The searchers'
# "*.json" states are cloudpickles, written whole by Tune; result.json is one line per result.)
JSON_STATE = re.compile(r"^experiment_state-.*\.json$")
EXPERIMENT_STATE = "experiment_state-*.json"
# The searchers' states: random search's (BasicVariantGenerator), or Optuna's wrapper's
# (SearchGenerator) with the study's own beside it. Without one a restored sweep would sample
# its sets again from the start.
RANDOM_STATE = "basic-variant-state-*.json"
WRAPPER_STATE = "search_gen_state-*.json"
STUDY_STATE = "searcher-state-*.pkl"
PICKLED_STATES = (RANDOM_STATE, WRAPPER_STATE, STUDY_STATE, "callback-states-*.pkl")


class _WholeFile(io.RawIOBase):
    """A file written under a temporary name, renamed over `path` on close (if complete)."""

    def __init__(self, path: str):
        super().__init__()
        self.path = path
        head, name = os.path.split(path)
        self.tmp = os.path.join(head, f".{name}{TMP_MARK}{uuid.uuid4().hex}")
        self.file = open(self.tmp, "wb")  # noqa: SIM115 - closed in close()
        self.failed = False
        self.checked = bool(JSON_STATE.match(name))

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:
        try:
            return self.file.write(data)
        except BaseException:
            self.failed = True
            raise

    def tell(self) -> int:
        return self.file.tell()

    def flush(self) -> None:
        if not self.file.closed:
            self.file.flush()

    def __del__(self):  # dropped unclosed (pyarrow's stream after a failed copy): never renamed into place
        self.failed = True
        self.close()

    def close(self) -> None:
        if self.closed:
            return
        try:
            self.file.close()
            if not self.failed and self._complete():
                os.replace(self.tmp, self.path)
        finally:
            if os.path.exists(self.tmp):
                os.unlink(self.tmp)
            super().close()

    def _complete(self) -> bool:
        if not self.checked:
            return True
        try:
            json.loads(Path(self.tmp).read_bytes())
        except ValueError:  # a copy that overlapped Tune's rewrite of its staging file
            log.warning("pgservice: a copy of %s that is not complete JSON was dropped; the previous one is kept",
                        self.path)
            return False
        return True


class WholeFileHandler(pafs.FileSystemHandler):
    """pyarrow's local filesystem, except that every write replaces its file whole.

    Tune pickles it by name into tuner.pkl and each trial's state: renaming or moving the
    class breaks `--resume` of the sweeps already made."""

    def __init__(self):
        self.fs = pafs.LocalFileSystem()

    def __reduce__(self):  # stateless: each process (driver, trial workers) makes its own
        return (WholeFileHandler, ())

    def __eq__(self, other) -> bool:
        return isinstance(other, WholeFileHandler)

    def __hash__(self) -> int:
        return hash(WholeFileHandler)

    def get_type_name(self) -> str:
        return "pgservice-whole-file-local"

    def normalize_path(self, path):
        return self.fs.normalize_path(path)

    def get_file_info(self, paths):
        return self.fs.get_file_info(paths)

    def get_file_info_selector(self, selector):
        return self.fs.get_file_info(selector)

    def create_dir(self, path, recursive):
        self.fs.create_dir(path, recursive=recursive)

    def delete_dir(self, path):
        self.fs.delete_dir(path)

    def delete_dir_contents(self, path, missing_dir_ok=False):
        self.fs.delete_dir_contents(path, missing_dir_ok=missing_dir_ok)

    def delete_root_dir_contents(self):
        raise OSError("pgservice's Tune storage does not delete the root directory's contents")

    def delete_file(self, path):
        self.fs.delete_file(path)

    def move(self, src, dest):
        self.fs.move(src, dest)

    def copy_file(self, src, dest):
        target = _WholeFile(dest)
        try:
            with self.fs.open_input_stream(src, compression=None) as source:
                while chunk := source.read(1 << 20):
                    target.write(chunk)
        except BaseException:
            target.failed = True
            raise
        finally:
            target.close()

    def open_input_stream(self, path):
        return self.fs.open_input_stream(path, compression=None)  # bytes as stored, whatever the name

    def open_input_file(self, path):
        return self.fs.open_input_file(path)

    def open_output_stream(self, path, metadata):
        import pyarrow as pa

        return pa.PythonFile(_WholeFile(path), mode="w")

    def open_append_stream(self, path, metadata):
        return self.fs.open_append_stream(path, compression=None)


def storage_filesystem() -> pafs.FileSystem:
    """The filesystem Tune is given for a sweep's (local) storage path."""
    return pafs.PyFileSystem(WholeFileHandler())


def _newest(directory: Path, pattern: str) -> Path | None:
    found = sorted(directory.glob(pattern))  # names carry the session's timestamp: Tune takes the max
    return found[-1] if found else None


def check_saved_state(directory: Path) -> None:
    """Before a resume: each state file Tune will read (the newest of its kind) can be read.

    Then leftover temporary files of a killed writer are removed (nothing ever reads them).
    """
    state = _newest(directory, EXPERIMENT_STATE)
    if state is None:
        return  # nothing to resume: check_checkpoints refuses it, Tune's reading of it failing
    try:
        json.loads(state.read_bytes())
    except ValueError as err:
        _refuse(state, err)
    import ray.cloudpickle as cloudpickle

    newest = {pattern: _newest(directory, pattern) for pattern in PICKLED_STATES}
    for path in filter(None, newest.values()):
        try:
            with open(path, "rb") as f:
                cloudpickle.load(f)
        except Exception as err:  # noqa: BLE001 - cut short or otherwise unreadable
            _refuse(path, err)
    wrapper = newest[WRAPPER_STATE]
    if not (newest[RANDOM_STATE] or wrapper) or (wrapper and not newest[STUDY_STATE]):
        raise ConfigError(f"--resume: Tune's state cannot be restored: the searcher's state is missing in {directory} "
                          f"(the driver was stopped during the sweep's first snapshot); start it again under a new "
                          f"--name")
    for leftover in directory.rglob(f".*{TMP_MARK}*"):
        leftover.unlink(missing_ok=True)


def _refuse(path: Path, err: BaseException) -> NoReturn:
    raise ConfigError(f"--resume: Tune's state cannot be restored: {path} is cut short or corrupt "
                      f"({type(err).__name__}: {one_line(err, 120)})") from None


@contextmanager
def no_restart_on_a_failed_restore() -> Iterator[Use]:
    """Around Tuner.fit(): a restore Tune fails (only a resume restores) raises RestoreFailed,
    where Tune would start the experiment over (orchestration/ray_internals.py)."""
    with restore_guard() as use:
        yield use
