"""Fault injection for the reliability tests: PGSERVICE_FAULT=raise:N, kill:N, nan:N,
kill-uploaded:N or kill-upload:N.

The driver reads the variable when the sweep starts (an unknown fault or a bad N is bad
input) and keeps it in the sweep spec; a trial's first attempt then raises, SIGKILLs its own
worker process, or writes NaN into the first active repetition's actor weights, after N
updates. Two faults hit the curve files (tracking/curves.py): `kill-uploaded` SIGKILLs the
worker at its first commit after N updates that wrote a chunk, once the chunk is uploaded
and named in the manifest but before the checkpoint is taken; `kill-upload` makes the
trial's tracking writer, at its first chunk after N updates, upload only the first half of
the file and then SIGKILL the worker and itself (a chunk cut off mid-upload, never named in
the manifest). Restored attempts run clean. (Ray ships a failure injector for its own tests, but it
cannot put a NaN into a repetition at update N.)
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass

from pgservice.errors import ConfigError

ENV_VAR = "PGSERVICE_FAULT"
ACTIONS = ("raise", "kill", "nan", "kill-uploaded", "kill-upload")


@dataclass
class Fault:
    action: str  # one of ACTIONS
    after_updates: int = 1

    @classmethod
    def parse(cls, text: str) -> Fault:
        action, _, n = text.partition(":")
        if action not in ACTIONS:
            raise ConfigError(f"{ENV_VAR}: unknown fault {action!r} (use {', '.join(a + ':N' for a in ACTIONS)})")
        try:
            after = int(n or 1)
        except ValueError:
            raise ConfigError(f"{ENV_VAR}: {n!r} is not a number of updates") from None
        if after < 0:
            raise ConfigError(f"{ENV_VAR}: the number of updates must be >= 0 (got {after})")
        return cls(action, after)

    def __str__(self) -> str:
        return f"{self.action}:{self.after_updates}"


def fault_from_environment() -> str | None:
    """PGSERVICE_FAULT, checked, as the spec keeps it (None when unset)."""
    text = os.environ.get(ENV_VAR)
    return str(Fault.parse(text)) if text else None


class FaultInjector:
    """Injects a trial's fault once, on its first attempt, after the given number of updates."""

    def __init__(self, spec: str | None, first_attempt: bool) -> None:
        self.fault = Fault.parse(spec) if spec and first_attempt else None

    def after_step(self, trainer, writer=None) -> None:
        fault = self.fault
        if fault is None or trainer.updates < fault.after_updates:
            return
        if fault.action == "kill-upload":
            if writer is not None:
                from pgservice.tracking.artifact_ops import CutNextUpload

                writer.send(CutNextUpload())
            self.fault = None
            return
        if fault.action == "kill-uploaded":
            return  # after_commit
        if fault.action == "nan":
            import torch

            with torch.no_grad():
                trainer.actor.params[0][0] = float("nan")
            self.fault = None
            return
        if fault.action == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError(f"injected fault after {trainer.updates} updates")

    def after_commit(self, trainer, chunks: int) -> None:
        """After a commit that wrote `chunks` curve chunks, before its checkpoint."""
        fault = self.fault
        if fault and fault.action == "kill-uploaded" and trainer.updates >= fault.after_updates and chunks:
            os.kill(os.getpid(), signal.SIGKILL)
