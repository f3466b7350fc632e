"""What benchmarks read off a tracking writer process: its CPU profile and a recording of its queue.

Both are off unless the writer's environment asks for them (tracking/writer.py: PROFILE_ENV,
RECORD_ENV): `profiled` runs the writer's loop under cProfile (benchmarks/profile_e2e.py
writer), a `Recorder` appends every message the writer takes to a file that `read_recording`
reads back (benchmarks/tracking_load.py replays a real trial's write stream without training).
"""

from __future__ import annotations

import os
import time


def profiled(directory: str, loop, *args):
    """loop(*args, tick) under cProfile (CPU seconds), its stats in directory/writer-<pid>.prof:
    written when the loop ends and every 10 s from tick, which the loop calls as it goes."""
    import cProfile

    profiler = cProfile.Profile(time.process_time)  # CPU seconds: what the writer takes from trainers
    path = os.path.join(directory, f"writer-{os.getpid()}.prof")
    last = [time.monotonic()]

    def dump() -> None:
        # Also every 10 s: a sweep's worker (and its writer) may be killed, not stopped.
        if time.monotonic() - last[0] >= 10.0:
            profiler.dump_stats(path)  # (it disables the profiler)
            profiler.enable()
            last[0] = time.monotonic()

    profiler.enable()
    try:
        return loop(*args, dump)
    finally:
        profiler.disable()
        profiler.dump_stats(path)


class Recorder:
    """Appends (seconds since start, message) pickles to a file; flushed per message."""

    def __init__(self, directory: str) -> None:
        import pickle

        os.makedirs(directory, exist_ok=True)
        self._dump = pickle.dump
        self._file = open(os.path.join(directory, f"writer-{os.getpid()}.pickle"), "ab")
        self._start = time.monotonic()

    def __call__(self, message: object) -> None:
        self._dump((time.monotonic() - self._start, message), self._file)
        self._file.flush()


def read_recording(path: str) -> list[tuple[float, object]]:
    """A recorded write stream: the (seconds since the writer started, message) pairs in order."""
    import pickle

    out = []
    with open(path, "rb") as f:
        while True:
            try:
                out.append(pickle.load(f))
            except EOFError:
                return out
