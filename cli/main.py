"""Entry point of the `ccrig` console script: importing the command modules registers them."""

from cli import (
    data,  # noqa: F401  (collect, info)
    demo,  # noqa: F401  (reproduce, demo)
    hub,  # noqa: F401  (push, pull)
    rl,  # noqa: F401  (offline-rl, eval, finetune)
    vae,  # noqa: F401  (train-vae, vae-report)
)
from cli.app import app


def main() -> None:
    app()


if __name__ == "__main__":
    main()
