"""The `conedata` command group: version, schema, demo and clear errors."""

from __future__ import annotations

import json
import re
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
    # One spelling in what a person reads, "unlabelled" as the CLI's `predict --only unlabelled`.
    assert re.search(r": 40 images, \d+ labelled, \d+ rejected, \d+ unlabelled", result.output)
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
         "Error: cannot reach S3 at http://127.0.0.1:{port}"),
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


# ---- bad input, command by command: one sentence, exit 2, no Python class name ------------

MISSING = "{tmp}/mistyped"


@pytest.fixture(scope="module")
def places(tmp_path_factory: pytest.TempPathFactory, moto_endpoint: str) -> dict[str, str]:
    """A small demo store, an empty folder, a users file, and a moto endpoint without a bucket."""
    tmp = tmp_path_factory.mktemp("bad-input")
    out = CliRunner().invoke(main, ["demo", "--out", str(tmp / "demo"), "--count", "12"])
    assert out.exit_code == 0, out.output
    (tmp / "empty").mkdir()
    return {"tmp": str(tmp), "demo": str(tmp / "demo"), "empty": str(tmp / "empty"),
            "s3": moto_endpoint}


BAD_INPUT = [
    (["validate", "--store", MISSING], "store folder {tmp}/mistyped does not exist"),
    (["validate", "--store", "s3://"], "S3 URL has no bucket: 's3://'"),
    (["validate", "--store", "ftp://host/x"], "unsupported store URL 'ftp://host/x'"),
    (["validate", "--store", "s3://no-such-bucket/x", "--endpoint-url", "{s3}"],
     "bucket 'no-such-bucket' does not exist at {s3}"),
    (["build", "--store", MISSING, "--out", "{tmp}/r"], "store folder {tmp}/mistyped does not"),
    (["build", "--store", "{demo}", "--out", "{tmp}/r", "--size", "5"], "--size must be 0"),
    (["copy", MISSING, "{tmp}/copy"], "store folder {tmp}/mistyped does not exist"),
    (["copy", "{demo}", "{demo}/inside"], "one inside the other"),
    (["report", "--store", MISSING], "store folder {tmp}/mistyped does not exist"),
    (["report", "--release", "{demo}", "--out", "{tmp}/r.html"], "is not a release"),
    (["restore", "--store", "{demo}", "cone_img/none.jpg"], "no kept versions"),
    (["gold", "add", "--store", MISSING, "--from-accepted"], "store folder {tmp}/mistyped"),
    (["clean", "--store", "{demo}", "--rule", "bogus"], "unknown rule 'bogus'"),
    (["predict", "--store", MISSING, "--model", "{empty}"], "store folder {tmp}/mistyped does"),
    (["evaluate", "--store", MISSING, "--predictions"], "store folder {tmp}/mistyped does not"),
    (["localize", "--frames", "{empty}", "--calib", "{tmp}/c", "--out", "{tmp}/c.jsonl"],
     "has no left/ folder"),
    (["demo", "--out", "{demo}"], "is not empty"),
    (["serve", "--store", MISSING, "--no-auth"], "store folder {tmp}/mistyped does not exist"),
    (["users", "add", "bob", "--users", "{tmp}/u.json", "--password", "short"],
     "password must be at least 8 characters"),
    (["users", "list", "--users", "{tmp}/u.json"], "users file {tmp}/u.json does not exist"),
    (["users", "remove", "bob", "--users", "{tmp}/u.json"], "users file {tmp}/u.json does not"),
]


@pytest.mark.parametrize(("args", "message"), BAD_INPUT, ids=lambda v: "-".join(v[:2])
                         if isinstance(v, list) else None)
def test_bad_input_is_one_sentence_and_exit_2(places: dict[str, str], args: list[str],
                                              message: str) -> None:
    result = CliRunner().invoke(main, [a.format(**places) for a in args])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 2, result.output
    assert lines == [lines[-1]] and lines[-1].startswith("Error: "), result.output
    assert message.format(**places) in lines[-1]
    # No Python class name: StoreError:, ValueError:, ReleaseError:, LocalStore('…'), [Errno 2]
    assert not re.search(r"\w+(Error|Exception):|\w+Store\(|\[Errno", lines[-1]), lines[-1]


def test_s3_without_credentials_is_bad_input(places: dict[str, str]) -> None:
    result = CliRunner().invoke(
        main, ["validate", "--store", "s3://cones/x", "--endpoint-url", places["s3"]],
        env={"AWS_ACCESS_KEY_ID": None, "AWS_SECRET_ACCESS_KEY": None, "AWS_PROFILE": None,
             "AWS_SHARED_CREDENTIALS_FILE": "/nonexistent", "AWS_CONFIG_FILE": "/nonexistent",
             "AWS_EC2_METADATA_DISABLED": "true"})
    assert result.exit_code == 2, result.output
    assert result.output.strip() == f"Error: no AWS credentials for s3://cones/x at {places['s3']}"


def test_the_password_rule_is_said_before_it_refuses(places: dict[str, str]) -> None:
    runner = CliRunner()
    assert "At least 8 characters" in runner.invoke(main, ["users", "add", "--help"]).output
    users = f"{places['tmp']}/prompted.json"
    result = runner.invoke(main, ["users", "add", "ann", "--users", users],
                           input="longenough\nlongenough\n")
    assert result.exit_code == 0, result.output
    assert result.output.startswith("Password (at least 8 characters): ")
