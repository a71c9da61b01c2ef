"""The `conedata` command group: version, schema, demo and clear errors."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from cli import main
from conedata import __version__
from conedata.schema import parse_annotation
from conedata.storage import LocalStore


@pytest.fixture
def runner() -> CliRunner:
    return CliRunner()


def test_version(runner: CliRunner) -> None:
    result = runner.invoke(main, ["--version"])
    assert result.exit_code == 0, result.output
    assert __version__ in result.output


def test_help_lists_working_commands(runner: CliRunner) -> None:
    result = runner.invoke(main, ["--help"])
    assert result.exit_code == 0, result.output
    for name in ("demo", "schema"):
        assert name in result.output
    for name, command in main.commands.items():
        # Every listed command answers --help: nothing is a placeholder.
        sub = runner.invoke(main, [name, "--help"])
        assert sub.exit_code == 0, (name, sub.output)
        assert command.help, name


def test_schema_prints_json_schema(runner: CliRunner) -> None:
    result = runner.invoke(main, ["schema"])
    assert result.exit_code == 0, result.output
    schema = json.loads(result.output)
    assert schema["title"] == "Annotation"
    assert "keypoints" in schema["properties"]


def test_demo_writes_a_store(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "data"
    result = runner.invoke(main, ["demo", "--out", str(out), "--count", "40", "--seed", "3"])
    assert result.exit_code == 0, result.output
    store = LocalStore(out)
    images = list(store.list("cone_img/"))
    annotations = list(store.list("annotations/"))
    assert len(images) == 40
    assert 0 < len(annotations) < 40
    for key in annotations:
        parse_annotation(store.get(key)[0])


def test_demo_same_seed_same_bytes(runner: CliRunner, tmp_path: Path) -> None:
    for name in ("a", "b"):
        result = runner.invoke(main, ["demo", "--out", str(tmp_path / name), "--count", "12"])
        assert result.exit_code == 0, result.output
    a, b = LocalStore(tmp_path / "a"), LocalStore(tmp_path / "b")
    keys = list(a.list())
    assert keys == list(b.list())
    assert all(a.get(k)[0] == b.get(k)[0] for k in keys)


def _dead_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["demo", "--out", "s3://cones/x", "--endpoint-url", "http://127.0.0.1:{port}"],
         "StoreUnavailable: cannot reach S3 at http://127.0.0.1:{port}"),
        (["demo", "--out", "ftp://host/x"], "unsupported store URL"),
        (["demo", "--count", "0"], "Invalid value for '--count'"),
    ],
)
def test_errors_are_one_line(runner: CliRunner, args: list[str], message: str) -> None:
    port = _dead_port()
    result = runner.invoke(main, [a.format(port=port) for a in args])
    assert result.exit_code != 0
    assert message.format(port=port) in result.output
    assert "Traceback" not in result.output


def test_installed_command_runs() -> None:
    exe = Path(sys.executable).parent / "conedata"
    out = subprocess.run([str(exe), "--version"], capture_output=True, text=True, check=True)
    assert __version__ in out.stdout
