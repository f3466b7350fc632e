"""Every MLflow tag, run kind and metric name pgservice writes, and that `pgservice report` reads.

Writers (tracking/reporter.py, tracking/sweep_runs.py) and readers (tracking/study_runs.py,
reporting/) name runs, tags and metrics only through this module, so a name changes in one
place. The run tree: a sweep or ablation run (`Kind.SWEEP` / `Kind.ABLATION`) -> one run per
trial (`Kind.TRIAL`; `Kind.SET` for `pgservice train`, `Kind.CONFIRM` for `--confirm`) -> one
run per repetition (`Kind.REPETITION`).
"""

from __future__ import annotations


class Kind:
    """Values of the `Tag.KIND` tag: what a run is in the run tree."""

    SWEEP = "sweep"
    ABLATION = "ablation"
    TRIAL = "trial"
    SET = "set"
    CONFIRM = "confirm"
    REPETITION = "repetition"
    STUDIES = (SWEEP, ABLATION)  # the parents `pgservice report` reads


class ExperimentTag:
    # What the MLflow UI reads to open an experiment as model training (not its GenAI mode).
    KIND = "mlflow.experimentKind"
    TRAINING = "custom_model_development"


class Tag:
    PARENT = "mlflow.parentRunId"
    DESCRIPTION = "mlflow.note.content"  # a run's description in the MLflow UI
    KIND = "pgservice.kind"
    COMMAND = "pgservice.command"
    SWEEP = "pgservice.sweep"  # on every run below a sweep: the sweep run's id
    SWEEP_NAME = "sweep_name"
    TRIAL_ID = "trial_id"
    VARIANT = "variant"
    NODE_ID = "pgservice.node_id"
    REPETITION = "repetition"
    STATUS = "status"
    REASON = "reason"
    GIT_SHA = "git_sha"
    REGISTERED_MODEL = "registered_model"
    # A trial's resume bookkeeping
    RESTORED = "pgservice.restored"  # how many times the trial was restored from a checkpoint
    COMMITTED_UPDATE = "pgservice.committed_update"  # MLflow holds the events up to this update
    CREATE_TOKEN = "pgservice.create_token"  # makes run creation idempotent across retries
    # Runs left aside
    SUPERSEDED = "pgservice.superseded"  # a resumed sweep trained this set again (run deleted)
    ORPHANED = "pgservice.orphaned"  # a killed driver's trial the resumed sweep does not include
    DUPLICATE_OF = "pgservice.duplicate_of"  # a second run a lost creation request left behind
    PRUNED = "pgservice.pruned"  # the sweep's scheduler stopped this trial: the episode it stopped at
    # A repetition's per-episode series (tracking/curves.py)
    CURVE_FORMAT = "pgservice.curve_format"  # set at creation: the series is in Parquet files, not train_return
    CURVE = "pgservice.curve"  # the manifest: the files that hold the series, in order
    MODEL_URI_PREFIX = "model_uri."
    ADOPTED_PREFIXES = ("pgservice.", MODEL_URI_PREFIX)  # the tags a restored trial reads back

    @staticmethod
    def model_uri(name: str) -> str:
        """The tag holding the URI of a repetition's logged model ("actor" or "critic")."""
        return f"{Tag.MODEL_URI_PREFIX}{name}"


class VersionTag:
    """Tags on a registered model version: where it came from."""

    SWEEP = "sweep"
    SWEEP_RUN_ID = "sweep_run_id"
    TRIAL_ID = "trial_id"
    TRIAL_RUN_ID = "trial_run_id"
    REPETITION_RUN_ID = "repetition_run_id"
    SET = "set"  # the hyperparameter set, as JSON


class Alias:
    """Aliases of a registered model's versions."""

    BEST = "best"  # the best actor of the newest sweep that registered one
    CONFIRMED = "confirmed"  # ... whose set then validated on every --confirm seed


class Metric:
    # per repetition, over training (step = episodes trained), every metrics_every() updates
    TRAIN_RETURN_MEAN = "train_return_mean"  # the mean return of the episodes since the previous point
    SIGMA = "sigma"
    TRAIN_RETURN_LAST100 = "train_return_last100"
    ACTOR_LOSS = "actor_loss"
    CRITIC_LOSS = "critic_loss"
    # per repetition, per validation attempt (step = attempt)
    VALIDATION_MEAN = "validation_mean"
    VALIDATION_TRAIN_EPISODES = "validation_train_episodes"
    # per repetition, at its end
    TRAIN_EPISODES = "train_episodes"
    VALIDATION_ATTEMPTS = "validation_attempts"
    SOLVED = "solved"
    WALL_SECONDS = "wall_seconds"
    CRITERION_EPISODES = "criterion_episodes"
    VALIDATION_BEST = "validation_best"
    VALIDATION_LAST = "validation_last"
    # per set or trial
    SOLVED_COUNT = "solved_count"
    REPETITIONS = "repetitions"
    MEAN_VALIDATION_RETURN = "mean_validation_return"
    OBJECTIVE = "objective"
    PROGRESS = "progress"  # the scheduler's judged quantity (orchestration/progress.py), step = episodes trained
    TRACKING_OUTAGE_SECONDS = "tracking_outage_seconds"
    # per sweep
    TRIALS = "trials"
    TRIALS_COMPLETED = "trials_completed"
    TRIALS_PRUNED = "trials_pruned"
    BEST_OBJECTIVE = "best_objective"
    BEST_SOLVED = "best_solved"
    BEST_MEAN_VALIDATION_RETURN = "best_mean_validation_return"
    # per sweep, after --confirm
    CONFIRM_SOLVED = "confirm_solved"
    CONFIRM_REPETITIONS = "confirm_repetitions"
    CONFIRM_MEAN_VALIDATION_RETURN = "confirm_mean_validation_return"
    CONFIRM_OBJECTIVE = "confirm_objective"
    SEARCH_BEST_OBJECTIVE = "search_best_objective"
    # Before the curve format (Tag.CURVE_FORMAT): every episode's return, step = episode index.
    # Read from runs without the format; written only with PGSERVICE_EPISODE_METRICS=1.
    TRAIN_RETURN = "train_return"


# One metric point as the reporter builds it and the ops carry it: (name, value, timestamp ms, step).
MetricPoint = tuple[str, float, int, int]


class Artifact:
    """Artifact paths inside a run."""

    SWEEP_RESULTS_CSV = "sweep_results.csv"
    SWEEP_RESULTS_JSON = "sweep_results.json"
    REPORT_DIR = "report"
    CURVE_MERGED = "curve/episodes.parquet"  # a repetition's whole series, once it ended

    @staticmethod
    def curve_chunk(start: int, end: int) -> str:
        """The episodes [start, end) of a repetition's series, written while it trains."""
        return f"curve/chunks/episodes_{start:09d}-{end:09d}.parquet"

    @staticmethod
    def validation(attempt: int) -> str:
        """A validation attempt's returns (JSON); its histogram is this with `_hist.png`."""
        return f"validation/attempt_{attempt}.json"

    @staticmethod
    def validation_histogram(attempt: int) -> str:
        return f"validation/attempt_{attempt}_hist.png"


# The per-update metrics are logged every this many updates, or more seldom where a budget
# would give a series more than MAX_SERIES_POINTS points (metrics_every).
UPDATE_METRICS_EVERY = 5
MAX_SERIES_POINTS = 480


def metrics_every(budget: int, update_every: int) -> int:
    """Every how many updates a repetition's per-update series get a point: UPDATE_METRICS_EVERY,
    or more where the budget's updates (at most ceil(budget / f)) would give more than
    MAX_SERIES_POINTS points (the MLflow UI charts at most 320 of a series anyway)."""
    updates = -(-int(budget) // max(1, int(update_every)))
    return max(UPDATE_METRICS_EVERY, -(-updates // MAX_SERIES_POINTS))
