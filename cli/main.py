"""Entry point of the `ccrig` console script: importing the command modules registers them."""

from cli import data, demo, hub, rl, vae  # noqa: F401  (the commands register on import)
from cli.app import app


def main() -> None:
    app()


if __name__ == "__main__":
    main()
