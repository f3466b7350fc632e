"""`python -m pgservice` is the `pgservice` command."""

from pgservice.cli.entry import run

run()
