"""CLI subcommands (see gaitdrake/cli.py)."""
