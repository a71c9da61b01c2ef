"""Which crops a model was trained on: the train split of the release its card names.

`conedata train` writes the release's path and manifest sha256 into the model's `card.md`; the
release's `inputs.csv` lists every crop it holds with its split group (source frame) and split.
`evaluate --store --predictions` leaves these crops out of its figures (and reports them apart):
a model scored on crops it has seen looks better than it is. Torch-free: only the card and the
release's files are read.
"""

from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

from conedata import dataset
from conedata.predict import ModelError

TRAIN = "train"
_CARD_MODEL = re.compile(r"^# Model `([^`]+)`", re.M)
_CARD_PATH = re.compile(r"^- path: `([^`]*)`$", re.M)
_CARD_SHA = re.compile(r"^- manifest\.json sha256: `([0-9a-f]{64})`$", re.M)


@dataclass(frozen=True)
class TrainedOn:
    """The crops (by name) and source frames of a release's train split."""

    release: str
    model: str | None  # the model whose card named the release (None: --release alone)
    names: frozenset[str]
    groups: frozenset[str]

    def seen(self, name: str, group: str) -> str | None:
        """'train' for a crop of the train split, 'frame' for another crop of one of its frames
        (the same camera frame as a training crop), None for a crop the model has not seen."""
        if name in self.names:
            return "train"
        return "frame" if group in self.groups else None


def _card(model_dir: Path) -> tuple[str, str, str]:
    """(model id, release path, release manifest sha256) from the model's card.md."""
    try:
        text = (model_dir / "card.md").read_text()
    except OSError:
        raise ModelError(f"{model_dir} has no card.md naming the release it was trained on: "
                         "give --release") from None
    model, path, sha = (_CARD_MODEL.search(text), _CARD_PATH.search(text), _CARD_SHA.search(text))
    if not (model and path and sha):
        raise ModelError(f"{model_dir}/card.md does not name its release (path and manifest "
                         "sha256): give --release")
    return model.group(1), path.group(1), sha.group(1)


def trained_on(model_dir: str | Path | None, release: str | Path | None) -> TrainedOn | None:
    """The train split of the model's release (its card's, or `release`, which must then be
    that very release); None when neither is given. ModelError for a release that is gone or
    is not the one the card names."""
    if model_dir is None and release is None:
        return None
    model = None
    if model_dir is not None:
        model, path, sha = _card(Path(model_dir))
        where = Path(release) if release is not None else Path(path)
        if not (where / "manifest.json").exists():
            raise ModelError(f"model {model} was trained on release {path} (its card.md), which "
                             "is not there: give --release where it is now")
        if dataset.manifest(where)["sha256"] != sha:
            raise ModelError(f"release {where} is not the one model {model} was trained on "
                             f"(its card.md names manifest sha256 {sha[:12]}…)")
    else:
        where = Path(str(release))
        dataset.manifest(where)  # a ReleaseError if it is not a release
    names, groups = set(), set()
    try:
        with open(where / "inputs.csv", newline="") as f:
            for row in csv.DictReader(f):
                if row.get("split") == TRAIN:
                    names.add(row["crop"])
                    groups.add(row["group"])
    except (OSError, KeyError) as e:
        raise ModelError(f"{where}/inputs.csv does not list the release's crops: {e}") from None
    return TrainedOn(str(where), model, frozenset(names), frozenset(groups))
