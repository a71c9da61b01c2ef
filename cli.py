"""The `conedata` command: thin click commands over the conedata library and the app."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from functools import wraps
from typing import Any

import click

from conedata import __version__
from conedata.schema import SchemaError
from conedata.storage import StoreError


def clear_errors(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Turn library errors into one-line messages and exit 1, never a traceback."""

    @wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except (StoreError, SchemaError, OSError, ValueError) as e:
            raise click.ClickException(f"{type(e).__name__}: {e}") from None

    return wrapper


store_option = click.option(
    "--store",
    "store_url",
    default="./data",
    show_default=True,
    envvar="CONEDATA_STORE",
    help="Folder or s3://bucket/prefix.",
)
endpoint_option = click.option(
    "--endpoint-url",
    envvar="AWS_ENDPOINT_URL",
    default=None,
    help="S3 endpoint (SeaweedFS, MinIO, moto); default: AWS.",
)


@click.group()
@click.version_option(__version__, prog_name="conedata")
def main() -> None:
    """Label cone keypoints and build datasets from them."""


@main.command()
@click.option("--out", default="data", show_default=True, help="Folder or s3://bucket/prefix.")
@click.option("--count", type=click.IntRange(1, 1_000_000), default=300, show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@endpoint_option
@clear_errors
def demo(out: str, count: int, seed: int, endpoint_url: str | None) -> None:
    """Write a demo store of synthetic cone crops: half labelled, a few rejected, the rest new."""
    from conedata import synth
    from conedata.storage import open_store

    counts = synth.write_demo_store(open_store(out, endpoint_url), count, seed)
    click.echo(f"wrote {count} crops to {out}: " + ", ".join(f"{v} {k}" for k, v in counts.items()))


@main.command()
def schema() -> None:
    """Print the JSON Schema of the annotation file."""
    from conedata.schema import json_schema

    json.dump(json_schema(), sys.stdout, indent=2)
    click.echo()


# ---- dataset pipeline: validate, build, copy, crop, report (issue 4) ------------------------


@main.command()
@store_option
@endpoint_option
@click.option("--json", "json_path", type=click.Path(dir_okay=False), help="Write the full report here.")
@click.option("--strict", is_flag=True, help="Exit 1 if any error is found.")
@clear_errors
def validate(store_url: str, endpoint_url: str | None, json_path: str | None, strict: bool) -> None:
    """Read every annotation and image; report problems by reason."""
    from conedata import filters
    from conedata.storage import open_store

    rep = filters.validate(open_store(store_url, endpoint_url), progress=True)
    click.echo(filters.format_table(rep))
    if json_path:
        with open(json_path, "w") as f:
            json.dump(rep, f, indent=2)
        click.echo(f"full report: {json_path}")
    if strict and rep["errors"]:
        raise SystemExit(1)


# ---- end of dataset pipeline ----------------------------------------------------------------


if __name__ == "__main__":
    main()
