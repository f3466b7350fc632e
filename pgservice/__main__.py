"""`python -m pgservice` is the `pgservice` command."""

from pgservice.cli import run

run()
