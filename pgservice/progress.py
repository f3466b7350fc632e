"""A live rich view of one set's repetitions, as a Reporter, and the final table."""

from __future__ import annotations

import time

from rich.console import Console
from rich.live import Live
from rich.table import Table

from pgservice.engine.config import TrainConfig
from pgservice.engine.trainer import FinishEvent, RepetitionResult, UpdateEvent, ValidationEvent


class LiveProgress:
    """One row per repetition: state, episodes, last-100 mean, sigma, validations."""

    def __init__(self, config: TrainConfig, console: Console | None = None, refresh_per_second: float = 4) -> None:
        self.config = config
        self.console = console or Console(stderr=True)
        n = config.repetitions
        self.state = ["training"] * n
        self.episodes = [0] * n
        self.mean = [float("nan")] * n
        self.sigma = [float(config.sigma)] * n
        self.validations: list[list[float]] = [[] for _ in range(n)]
        self.reason: list[str | None] = [None] * n
        self._live: Live | None = None
        self._last = 0.0
        self._period = 1.0 / refresh_per_second

    def __enter__(self) -> LiveProgress:
        self._live = Live(self.table(), console=self.console, auto_refresh=False, transient=True)
        self._live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self._live is not None:
            self._live.__exit__(*exc)
            self._live = None

    def table(self) -> Table:
        cfg = self.config
        t = Table(title=f"{cfg.variant} on {cfg.env}  sigma0={cfg.sigma} gamma={cfg.gamma} f={cfg.update_every}"
                  + (f" n={cfg.depth}" if cfg.algo == "actor-critic" else ""))
        for col in ("rep", "seed", "state", "episodes", "last-100", "sigma", "validations"):
            t.add_column(col, justify="right" if col not in ("state", "validations") else "left")
        for i, seed in enumerate(cfg.seeds()):
            state = self.state[i] + (f" ({self.reason[i]})" if self.reason[i] else "")
            vals = ", ".join(f"{v:.1f}" for v in self.validations[i]) or "-"
            mean = "-" if self.mean[i] != self.mean[i] else f"{self.mean[i]:.1f}"
            t.add_row(str(i), str(seed), state, str(self.episodes[i]), mean, f"{self.sigma[i]:.4f}", vals)
        return t

    def _refresh(self, force: bool = False) -> None:
        now = time.monotonic()
        if self._live is not None and (force or now - self._last >= self._period):
            self._last = now
            self._live.update(self.table(), refresh=True)

    def on_update(self, event: UpdateEvent) -> None:
        for j, i in enumerate(event.rows):
            self.state[i] = event.states[j]
            self.episodes[i] = event.first_episode[j] + len(event.returns[j])
            self.mean[i] = event.recent_mean[j]
            self.sigma[i] = event.sigma[j]
        self._refresh()

    def on_validation(self, event: ValidationEvent) -> None:
        self.validations[event.index].append(event.mean)
        self.state[event.index] = "solved" if event.passed else "retraining"
        self._refresh(force=True)

    def on_finish(self, event: FinishEvent) -> None:
        r = event.result
        self.state[r.index] = r.status
        self.reason[r.index] = r.reason
        self._refresh(force=True)


def results_table(config: TrainConfig, results: list[RepetitionResult], wall_seconds: float) -> Table:
    solved = sum(r.status == "solved" for r in results)
    t = Table(title=f"{config.variant} on {config.env}: {solved}/{len(results)} solved in {wall_seconds:.1f} s")
    for col in ("seed", "status", "reason", "train episodes", "criterion at", "validations"):
        t.add_column(col)
    for r in results:
        t.add_row(
            str(r.seed),
            r.status,
            r.reason or "",
            str(r.train_episodes),
            "-" if r.criterion_episodes is None else str(r.criterion_episodes),
            ", ".join(f"{v:.2f}" for v in r.validations) or "-",
        )
    return t
