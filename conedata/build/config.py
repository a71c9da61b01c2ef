"""The build's settings: one frozen dataclass, checked by its pydantic model from flags and
config files alike, each bad setting one line."""

from __future__ import annotations

import functools
import json
import os
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError

from conedata import augment, export
from conedata.split import DEFAULT_SALT, SPLITS

KAGGLE_LICENSES = ("CC0-1.0", "CC-BY-4.0", "CC-BY-SA-4.0", "CC-BY-NC-SA-4.0", "ODbL-1.0",
                   "apache-2.0", "GPL-3.0", "copyright-authors", "other", "unknown")


MIN_SIZE = 16  # the smallest side a keypoint model can use; 0 keeps each crop's own size
PLACEHOLDER_KAGGLE_ID = "your-kaggle-user/cone-keypoints"
# Kaggle's client refuses slugs outside 6-50 characters; its site takes a-z, 0-9 and '-'.
KAGGLE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]*/[a-z0-9][a-z0-9-]{5,49}")


class BuildError(ValueError):
    """A build that cannot start: bad settings or an output folder in the way."""


@dataclass(frozen=True)
class BuildConfig:
    """Every setting that shapes the release (written into the manifest)."""

    size: int = 80
    rotations: tuple[int, ...] = (0, 90, 180, 270)
    augment_splits: tuple[str, ...] = ("train",)
    crop_jitter: float = 0.0
    crop_variants: int = 0
    mirror: bool = False
    split: tuple[int, ...] = (70, 20, 10)
    salt: str = DEFAULT_SALT
    keypoints: str = "all"
    drop: str = "errors"
    include_returned: bool = False  # release labels a reviewer returned, before they are fixed
    reviewed_only: bool = False  # release only labels a reviewer accepted
    formats: tuple[str, ...] = export.FORMATS
    quality: int = 95
    kaggle_id: str = PLACEHOLDER_KAGGLE_ID
    license: str = "CC-BY-4.0"
    title: str = "Cone keypoints (Formula Student)"
    archive: str | None = None

    @classmethod
    def load(cls, path: str | os.PathLike[str] | None, **overrides: Any) -> BuildConfig:
        """Defaults, then a JSON or TOML file, then the non-None overrides (CLI flags), each
        checked by the one pydantic model of the settings: a bad one is one BuildError line."""
        values: dict[str, Any] = {}
        if path:
            values = _read_settings(Path(path))
        values.update({k: v for k, v in overrides.items() if v is not None})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise BuildError(f"unknown build settings: {', '.join(unknown)}")
        return cls()._with(values)

    def _with(self, values: dict[str, Any]) -> BuildConfig:
        merged = asdict(self) | {k: _LISTS.get(k, _same)(v) for k, v in values.items()}
        try:
            cfg = _settings().validate_python(merged)
        except ValidationError as e:
            raise BuildError(_one_line(e)) from None
        cfg.check()
        return cfg

    def check(self) -> None:
        """Raise BuildError naming the first bad setting."""
        for name in ("rotations", "augment_splits", "formats"):
            values = getattr(self, name)
            twice = sorted({str(v) for v in values if values.count(v) > 1})
            if twice:
                raise BuildError(f"--{name.replace('_', '-')} names {', '.join(twice)} more than "
                                 "once: each value may appear once")
        bad = [r for r in self.rotations if r not in augment.ROTATIONS]
        if bad or not self.rotations:
            raise BuildError(f"--rotations takes values from 0,90,180,270, got {self.rotations}")
        if not set(self.augment_splits) <= set(SPLITS):
            raise BuildError(f"--augment-splits takes train,val,test, got {self.augment_splits}")
        if not self.formats or not set(self.formats) <= set(export.FORMATS):
            raise BuildError(f"--formats takes {','.join(export.FORMATS)}, got {self.formats}")
        if len(self.split) != 3 or any(p < 0 for p in self.split) or sum(self.split) != 100:
            raise BuildError("--split must be three percentages train,val,test summing to 100, "
                             f"got {','.join(str(p) for p in self.split)}")
        if not (self.size == 0 or MIN_SIZE <= self.size <= 4096):
            raise BuildError(f"--size must be 0 (native) or a side of {MIN_SIZE}-4096 px, got "
                             f"{self.size}")
        if "npz" in self.formats and not self.size:
            raise BuildError("npz needs one image size: give --size, or drop npz from --formats")
        if self.keypoints not in ("all", "stripe"):
            raise BuildError(f"--keypoints is all or stripe, got {self.keypoints!r}")
        if self.keypoints == "stripe" and "legacy" in self.formats:
            raise BuildError("legacy needs --keypoints all: the authors' loader expects six points")
        if self.drop not in ("errors", "warnings"):
            raise BuildError(f"--drop is errors or warnings, got {self.drop!r}")
        if self.include_returned and self.reviewed_only:
            raise BuildError("--reviewed-only releases accepted labels only: it cannot also "
                             "--include-returned")
        if not 0 <= self.crop_jitter < 0.5:
            raise BuildError(f"--crop-jitter is a fraction in [0, 0.5), got {self.crop_jitter}")
        if not 0 <= self.crop_variants <= 20:
            raise BuildError(f"--crop-variants is 0-20, got {self.crop_variants}")
        if self.crop_variants and not self.crop_jitter:
            raise BuildError("--crop-variants needs a --crop-jitter above 0")
        if not 1 <= self.quality <= 100:
            raise BuildError(f"--quality is 1-100, got {self.quality}")
        if not KAGGLE_ID.fullmatch(self.kaggle_id):
            raise BuildError("--kaggle-id must be OWNER/SLUG, the slug 6-50 characters of "
                             f"a-z, 0-9 and '-' (Kaggle's rule), got {self.kaggle_id!r}")
        if self.license not in KAGGLE_LICENSES:
            raise BuildError(f"--license must be one of {', '.join(KAGGLE_LICENSES)}")
        if not 6 <= len(self.title) <= 50:
            raise BuildError("the title must be 6-50 characters (Kaggle)")
        if self.archive not in (None, "zip"):
            raise BuildError(f"--archive is zip, got {self.archive!r}")
        if self.archive and self.kaggle_id == PLACEHOLDER_KAGGLE_ID:
            raise BuildError("--archive packs the release for Kaggle: give --kaggle-id "
                             "OWNER/SLUG (the default is a placeholder that cannot upload)")

    @property
    def placeholder_id(self) -> bool:
        """Whether dataset-metadata.json carries the default id, which must be set to upload."""
        return self.kaggle_id == PLACEHOLDER_KAGGLE_ID

    def views(self, split: str) -> list[tuple[int, bool, int]]:
        """(variant, mirrored, rotation) of every output a crop of this split gets."""
        if split not in self.augment_splits:
            return [(0, False, 0)]
        variants = range(self.crop_variants + 1)
        mirrors = (False, True) if self.mirror else (False,)
        return [(v, m, r) for v in variants for m in mirrors for r in self.rotations]

    def command(self) -> str:
        """The `conedata build` line that rebuilds this release."""
        d = BuildConfig()
        parts = ["conedata build --store STORE --out DIR"]
        for f in fields(self):
            v = getattr(self, f.name)
            if v == getattr(d, f.name) and f.name not in ("size", "rotations", "split", "salt"):
                continue
            flag = "--" + f.name.replace("_", "-")
            if isinstance(v, bool):
                parts.append(flag) if v else None
            elif isinstance(v, tuple):
                parts.append(f"{flag} {','.join(str(x) for x in v)}")
            elif v is not None:
                parts.append(f"{flag} {v}")
        return " ".join(parts)


def _read_settings(path: Path) -> dict[str, Any]:
    """The settings of a JSON or TOML file, names as flags or as fields."""
    text = path.read_bytes()
    try:
        if path.suffix == ".toml":
            import tomllib

            values = tomllib.loads(text.decode())
        else:
            values = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise BuildError(f"{path} is not valid {path.suffix.lstrip('.').upper() or 'JSON'}: "
                         f"{e}") from None
    if not isinstance(values, dict):
        raise BuildError(f"{path} must hold a table of settings, not a {type(values).__name__}")
    return {str(k).replace("-", "_"): v for k, v in values.items()}


def _same(v: Any) -> Any:
    return v


def _items(v: Any) -> Any:
    """A comma-separated flag as its list of items (a list from a file stays as it is)."""
    if isinstance(v, str):
        return [x.strip() for x in v.split(",") if x.strip()]
    return v


# The settings given as lists: a flag is text, a file may hold either.
_LISTS: dict[str, Callable[[Any], Any]] = dict.fromkeys(
    ("rotations", "augment_splits", "formats", "split"), _items)


@functools.cache
def _settings() -> TypeAdapter[BuildConfig]:
    """The pydantic model of BuildConfig: the types of the flags and of a config file."""
    return TypeAdapter(BuildConfig)


def _one_line(e: ValidationError) -> str:
    err = e.errors()[0]
    name, *rest = err["loc"] or ("settings",)
    where = f"--{str(name).replace('_', '-')}" + "".join(f"[{p}]" for p in rest)
    more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return f"{where}: {err['msg']}, got {err['input']!r}{more}"


