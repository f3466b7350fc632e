"""The `pgservice` command line (typer): its commands, one module each, registered in the order
`pgservice --help` lists them."""

from __future__ import annotations

import typer

from pgservice.cli.ablation import reproduce_ablation
from pgservice.cli.report import report
from pgservice.cli.train import train
from pgservice.cli.tune import tune
from pgservice.cli.ui import ui

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help texts show defaults in [brackets]: not markup
    help="Experiment orchestration for policy-gradient RL on Gymnasium (REINFORCE, actor-critic).",
)


@app.callback()
def _root() -> None:
    """pgservice: train, tune, reproduce-ablation, report."""


app.command()(train)
app.command()(tune)
app.command("reproduce-ablation")(reproduce_ablation)
app.command()(report)
app.command()(ui)
