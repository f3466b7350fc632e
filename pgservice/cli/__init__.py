"""Command line: pgservice train | tune | reproduce-ablation | report | ui (typer + rich).

Bad input ends with one line on stderr naming the problem and exit status 2, before any
work is done or anything is written to MLflow. One module per command (cli/app.py registers
them); the entry point, its exit codes and Ray left at its end in cli/entry.py.
"""

from pgservice.cli.app import app
from pgservice.cli.entry import main, run

__all__ = ["app", "main", "run"]  # run: the console script (pyproject.toml)
