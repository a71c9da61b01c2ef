"""The README says what the Makefile does, and its model loop runs in order as written."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

from cli import main

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def test_the_readme_names_every_tool_make_test_runs() -> None:
    recipe = re.search(r"^test:.*\n((?:\t.*\n)+)", (ROOT / "Makefile").read_text(), re.M)
    assert recipe
    tools = {Path(line.split()[0]).name for line in recipe.group(1).splitlines()}
    tools = {t.replace("$(BIN)/", "") for t in tools}
    assert tools == {"ruff", "mypy", "pytest"}
    said = re.search(r"`make test` runs ([^.(]*)", README)
    assert said, "the README says what make test runs"
    assert set(re.findall(r"\w+", said.group(1))) - {"and"} == tools, said.group(0)


def model_loop() -> list[list[str]]:
    """The conedata commands of the README's first model-loop block, in order."""
    section = README.split("## The model loop")[1]
    block = section.split("```sh\n")[1].split("```")[0]
    return [shlex.split(line.split(" #")[0]) for line in block.splitlines()
            if line.startswith("conedata ")]


def _option(args: list[str], name: str, default: str | None = None) -> str | None:
    return args[args.index(name) + 1] if name in args else default


def test_the_model_loop_predicts_labelled_crops_before_it_scores_them() -> None:
    """Run in order, `evaluate --store --predictions` scores the predictions of labelled crops:
    the `predict` before it must make some, which its default (unlabelled only) does not.
    (Run whole, the block trains a model: about a minute here, past this suite's budget; it was
    run by hand in order on a fresh demo.)"""
    only = next(p for p in main.commands["predict"].params if p.name == "only")
    assert only.default == "unlabelled"
    commands = model_loop()
    assert [c[1] for c in commands] == ["train", "evaluate", "predict", "evaluate"]
    scored = [i for i, c in enumerate(commands) if c[1] == "evaluate" and "--predictions" in c]
    assert scored
    for i in scored:
        store = _option(commands[i], "--store", "./data")
        made = [c for c in commands[:i] if c[1] == "predict" and _option(c, "--store") == store]
        assert made, f"no predict on {store} before {shlex.join(commands[i])}"
        assert _option(made[-1], "--only", only.default) == "all", shlex.join(made[-1])
        # The model it scores is the one that predicted.
        assert _option(made[-1], "--model") == _option(commands[i], "--model")
