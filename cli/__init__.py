"""The `ccrig` command-line interface (typer)."""
