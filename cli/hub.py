"""`ccrig push` and `ccrig pull`: share datasets and runs through S3, a local mirror or the Hub."""

from __future__ import annotations

from pathlib import Path

import typer

from ccrig_data import storage
from cli.app import command

URL_HELP = "s3://BUCKET/PREFIX, file:///PATH or hf://datasets/ORG/NAME"
ENDPOINT_HELP = "S3 endpoint (default: AWS_ENDPOINT_URL or AWS)."


@command()
def push(
    path: Path = typer.Argument(..., help="Dataset or run directory to push."),
    url: str = typer.Argument(..., help=URL_HELP),
    tag: str = typer.Option(None, "--tag", help="Also point this tag at the new revision."),
    endpoint_url: str = typer.Option(None, "--endpoint-url", help=ENDPOINT_HELP),
    verify: bool = typer.Option(
        False, "--verify", help="Re-hash stored objects before skipping them; resend damaged ones."
    ),
) -> None:
    """Push PATH as a new immutable revision; moves main, the codebase version and --tag."""
    result = storage.push(path, url, tag=tag, endpoint_url=endpoint_url, verify=verify)
    typer.echo(
        f"pushed {result.files} files ({result.total_bytes / 1e6:.1f} MB) to {url}: "
        f"uploaded {result.uploaded} ({result.bytes_uploaded / 1e6:.1f} MB), "
        f"skipped {result.skipped} already stored"
    )
    typer.echo(f"revision {result.revision} (refs: {', '.join(result.refs)})")


@command()
def pull(
    url: str = typer.Argument(..., help=URL_HELP),
    out: Path = typer.Option(..., "--out", help="Destination directory."),
    revision: str = typer.Option(None, "--revision", help="Revision id or tag (default: main)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty destination."),
    endpoint_url: str = typer.Option(None, "--endpoint-url", help=ENDPOINT_HELP),
) -> None:
    """Pull a revision into --out, verifying every file's sha256 before it lands."""
    dest = storage.pull(url, out, revision=revision, overwrite=overwrite, endpoint_url=endpoint_url)
    typer.echo(f"pulled {url} ({revision or 'main'}) into {dest}")
