"""What the console shows: live views of a set's repetitions and of a sweep's trials, and the
final tables, all drawn by one table renderer (rich)."""

from __future__ import annotations

import os
import time
from abc import ABC, abstractmethod
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from pgservice.engine.config import FIELD_LETTERS, TrainConfig
from pgservice.engine.events import FinishEvent, UpdateEvent, ValidationEvent
from pgservice.engine.results import RepetitionResult


def output_console() -> Console:
    """The console commands print their results on. On a terminal, its width; piped or redirected
    (CI logs, `| tee`, a file), wide enough that no table cell is cut short ($COLUMNS still wins)."""
    console = Console()
    if not console.is_terminal and not os.environ.get("COLUMNS"):
        console = Console(width=240)
    return console


def render_table(title: str, columns: list[str], rows: list[list[str]], right: frozenset[str] = frozenset()) -> Table:
    """A rich table: columns in `right` right-justified, the others left."""
    t = Table(title=title)
    for col in columns:
        t.add_column(col, justify="right" if col in right else "left")
    for row in rows:
        t.add_row(*row)
    return t


def number_or_dash(x: float | None, fmt: str = ".2f") -> str:
    """x formatted, or '-' for None and NaN."""
    return "-" if x is None or x != x else format(x, fmt)


class _LiveView(ABC):
    """A transient rich Live display of `table()`, on stderr (or the console given)."""

    def __init__(self, console: Console | None = None) -> None:
        # Made on entry, not before: Tune pickles its callbacks, and a console holds a lock.
        self.console = console
        self.live: Live | None = None

    @abstractmethod
    def table(self) -> Table:
        """The table shown now."""

    def refresh(self) -> None:
        if self.live is not None:
            self.live.update(self.table(), refresh=True)

    def __enter__(self):
        console = self.console or Console(stderr=True)
        self.live = Live(self.table(), console=console, auto_refresh=False, transient=True)
        self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)
            self.live = None


class LiveProgress(_LiveView):
    """A Reporter: one row per repetition (state, episodes, last-100 mean, sigma, validations)."""

    def __init__(self, config: TrainConfig, console: Console | None = None, refresh_per_second: float = 4) -> None:
        super().__init__(console)
        self.config = config
        n = config.repetitions
        self.state = ["training"] * n
        self.episodes = [0] * n
        self.mean = [float("nan")] * n
        self.sigma = [float(config.sigma)] * n
        self.validations: list[list[float]] = [[] for _ in range(n)]
        self.reason: list[str | None] = [None] * n
        self._last = 0.0
        self._period = 1.0 / refresh_per_second

    def table(self) -> Table:
        cfg = self.config
        title = (f"{cfg.variant} on {cfg.env}  sigma0={cfg.sigma} gamma={cfg.gamma} f={cfg.update_every}"
                 + (f" n={cfg.depth}" if cfg.algo == "actor-critic" else ""))
        rows = []
        for i, seed in enumerate(cfg.seeds()):
            state = self.state[i] + (f" ({self.reason[i]})" if self.reason[i] else "")
            vals = ", ".join(f"{v:.1f}" for v in self.validations[i]) or "-"
            rows.append([str(i), str(seed), state, str(self.episodes[i]), number_or_dash(self.mean[i], ".1f"),
                         f"{self.sigma[i]:.4f}", vals])
        return render_table(title, ["rep", "seed", "state", "episodes", "last-100", "sigma", "validations"], rows,
                            right=frozenset({"rep", "seed", "episodes", "last-100", "sigma"}))

    def _refresh(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last >= self._period:
            self._last = now
            self.refresh()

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


_VIEWS: list[LiveTrials] = []  # this driver's live view of its sweep


def _current_view() -> LiveTrials | None:
    """The live view the Tune callback draws in: looked up when called, because a resumed
    sweep's callback is the one Tune saved with the sweep (a copy, unpickled)."""
    return _VIEWS[0] if _VIEWS else None


class LiveTrials(_LiveView):
    """A live view of the sweep's trials, fed by a Tune callback (runs in the driver): per
    trial its state, set, episodes trained against the budget and its current last-100 mean
    (the scheduler's `progress`, orchestration/progress.py), solved repetitions, mean validation."""

    def __init__(self, names: list[str], enabled: bool) -> None:
        super().__init__()
        self.names = names
        self.rows: dict[str, dict[str, Any]] = {}
        self.enabled = enabled
        _VIEWS[:] = [self]

    def callback(self):
        from ray.tune import Callback

        class _Callback(Callback):
            def on_trial_start(self, iteration, trials, trial, **info):
                _draw(trial, "RUNNING")

            def on_trial_result(self, iteration, trials, trial, result, **info):
                # done without the final report: the scheduler stops the trial here
                _draw(trial, "PRUNED" if result.get("done") and not result.get("complete") else "RUNNING", result)

            def on_trial_complete(self, iteration, trials, trial, **info):
                last = trial.last_result or {}
                _draw(trial, "TERMINATED" if last.get("complete") or not last else "PRUNED", last)

            def on_trial_error(self, iteration, trials, trial, **info):
                _draw(trial, "ERROR", trial.last_result)

        return _Callback()

    def set_trial(self, trial, state: str, result: dict | None = None) -> None:
        row = self.rows.setdefault(trial.trial_id, {"config": dict(trial.config)})
        row["state"] = state
        if result:
            row.update({k: result.get(k) for k in ("solved", "mean_validation_return", "objective",
                                                   "episodes_trained", "budget", "progress")})
        self.refresh()

    def table(self) -> Table:
        best = max((r.get("objective") or -1e18 for r in self.rows.values()), default=None)
        rows = []
        for tid, r in self.rows.items():
            cfg = r["config"]
            mark = " *" if best is not None and r.get("objective") == best and best > -1e18 else ""
            trained = "-" if r.get("episodes_trained") is None else f"{r['episodes_trained']}/{r.get('budget')}"
            rows.append([tid + mark, r["state"], *[str(cfg.get(n)) for n in self.names], trained,
                         number_or_dash(r.get("progress"), ".1f"), str(r.get("solved", "-")),
                         number_or_dash(r.get("mean_validation_return"))])
        return render_table("pgservice tune: trials", ["trial", "state", *self.names, "episodes", "last-100", "solved",
                                                       "mean val"], rows, right=frozenset({"episodes", "last-100"}))

    def __enter__(self):
        return super().__enter__() if self.enabled else self


def _draw(trial, state: str, result: dict | None = None) -> None:
    view = _current_view()
    if view is not None:
        view.set_trial(trial, state, result)


def set_results_table(config: TrainConfig, results: list[RepetitionResult], wall_seconds: float) -> Table:
    """`pgservice train`'s final table: one row per repetition."""
    solved = sum(r.status == "solved" for r in results)
    rows = [[str(r.seed), r.status, r.reason or "", str(r.train_episodes),
             "-" if r.criterion_episodes is None else str(r.criterion_episodes),
             ", ".join(f"{v:.2f}" for v in r.validations) or "-"] for r in results]
    return render_table(f"{config.variant} on {config.env}: {solved}/{len(results)} solved in {wall_seconds:.1f} s",
                        ["seed", "status", "reason", "train episodes", "criterion at", "validations"], rows)


def sweep_results_table(entries: list[dict[str, Any]], names: list[str]) -> Table:
    """A sweep's final table: the sets by objective (the report's Tables 2-3), then the sets
    the scheduler stopped (status PRUNED, at the episode shown), then errored ones."""
    errors = any(e.get("error") for e in entries)
    rows = []
    for i, e in enumerate(entries, 1):
        reps = e["repetitions"]
        episodes = e.get("episodes_trained")
        rows.append([str(i), str(e["trial_id"]).split("_")[-1], *[str(e["params"][n]) for n in names],
                     f"{e['solved']}/{len(reps)}" if reps else "-", number_or_dash(e["mean_validation_return"]),
                     "-" if episodes is None else str(episodes), e["status"],
                     *([e.get("error") or ""] if errors else [])])
    columns = ["#", "trial", *[FIELD_LETTERS.get(n, n) for n in names], "solved", "mean val", "episodes", "status",
               *(["error"] if errors else [])]
    return render_table("sets by objective: validated repetitions, then mean validation return", columns, rows,
                        right=frozenset({"episodes"}))
