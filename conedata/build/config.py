"""The build's settings: one frozen pydantic dataclass whose validators check flags, config
files and direct construction alike, each bad setting one line."""

from __future__ import annotations

import functools
import json
import os
import re
from collections.abc import Callable
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError, ValidationInfo, field_validator, model_validator
from pydantic.dataclasses import dataclass
from pydantic_core import PydanticCustomError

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


def _bad(message: str) -> PydanticCustomError:
    """A bad setting, told as `message` alone (no pydantic prefix)."""
    return PydanticCustomError(_BAD, "{message}", {"message": message})


_BAD = "bad_build_setting"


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
    compress: bool = False  # npz/ deflated: smaller, slower to build and load (export.Writer)
    quality: int = 95
    kaggle_id: str = PLACEHOLDER_KAGGLE_ID
    license: str = "CC-BY-4.0"
    title: str = "Cone keypoints (Formula Student)"
    archive: str | None = None

    @field_validator("rotations", "augment_splits", "formats")
    @classmethod
    def _once(cls, values: tuple[Any, ...], info: ValidationInfo) -> tuple[Any, ...]:
        twice = sorted({str(v) for v in values if values.count(v) > 1})
        if twice:
            raise _bad(f"--{str(info.field_name).replace('_', '-')} names {', '.join(twice)} "
                       "more than once: each value may appear once")
        return values

    @field_validator("rotations")
    @classmethod
    def _rotations(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if not v or any(r not in augment.ROTATIONS for r in v):
            raise _bad(f"--rotations takes values from 0,90,180,270, got {v}")
        return v

    @field_validator("augment_splits")
    @classmethod
    def _augment_splits(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not set(v) <= set(SPLITS):
            raise _bad(f"--augment-splits takes train,val,test, got {v}")
        return v

    @field_validator("formats")
    @classmethod
    def _formats(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v or not set(v) <= set(export.FORMATS):
            raise _bad(f"--formats takes {','.join(export.FORMATS)}, got {v}")
        return v

    @field_validator("split")
    @classmethod
    def _split(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if len(v) != 3 or any(p < 0 for p in v) or sum(v) != 100:
            raise _bad("--split must be three percentages train,val,test summing to 100, "
                       f"got {','.join(str(p) for p in v)}")
        return v

    @field_validator("size")
    @classmethod
    def _size(cls, v: int) -> int:
        if not (v == 0 or MIN_SIZE <= v <= 4096):
            raise _bad(f"--size must be 0 (native) or a side of {MIN_SIZE}-4096 px, got {v}")
        return v

    @field_validator("keypoints")
    @classmethod
    def _keypoints(cls, v: str) -> str:
        if v not in ("all", "stripe"):
            raise _bad(f"--keypoints is all or stripe, got {v!r}")
        return v

    @field_validator("drop")
    @classmethod
    def _drop(cls, v: str) -> str:
        if v not in ("errors", "warnings"):
            raise _bad(f"--drop is errors or warnings, got {v!r}")
        return v

    @field_validator("crop_jitter")
    @classmethod
    def _crop_jitter(cls, v: float) -> float:
        if not 0 <= v < 0.5:
            raise _bad(f"--crop-jitter is a fraction in [0, 0.5), got {v}")
        return v

    @field_validator("crop_variants")
    @classmethod
    def _crop_variants(cls, v: int) -> int:
        if not 0 <= v <= 20:
            raise _bad(f"--crop-variants is 0-20, got {v}")
        return v

    @field_validator("quality")
    @classmethod
    def _quality(cls, v: int) -> int:
        if not 1 <= v <= 100:
            raise _bad(f"--quality is 1-100, got {v}")
        return v

    @field_validator("kaggle_id")
    @classmethod
    def _kaggle_id(cls, v: str) -> str:
        if not KAGGLE_ID.fullmatch(v):
            raise _bad("--kaggle-id must be OWNER/SLUG, the slug 6-50 characters of a-z, 0-9 "
                       f"and '-' (Kaggle's rule), got {v!r}")
        return v

    @field_validator("license")
    @classmethod
    def _license(cls, v: str) -> str:
        if v not in KAGGLE_LICENSES:
            raise _bad(f"--license must be one of {', '.join(KAGGLE_LICENSES)}")
        return v

    @field_validator("title")
    @classmethod
    def _title(cls, v: str) -> str:
        if not 6 <= len(v) <= 50:
            raise _bad("the title must be 6-50 characters (Kaggle)")
        return v

    @field_validator("archive")
    @classmethod
    def _archive(cls, v: str | None) -> str | None:
        if v not in (None, "zip"):
            raise _bad(f"--archive is zip, got {v!r}")
        return v

    @model_validator(mode="after")
    def _together(self) -> BuildConfig:
        """The settings that are each good alone but not with one another."""
        if "npz" in self.formats and not self.size:
            raise _bad("npz needs one image size: give --size, or drop npz from --formats")
        if self.keypoints == "stripe" and "legacy" in self.formats:
            raise _bad("legacy needs --keypoints all: the authors' loader expects six points")
        if self.include_returned and self.reviewed_only:
            raise _bad("--reviewed-only releases accepted labels only: it cannot also "
                       "--include-returned")
        if self.crop_variants and not self.crop_jitter:
            raise _bad("--crop-variants needs a --crop-jitter above 0")
        if self.archive and self.kaggle_id == PLACEHOLDER_KAGGLE_ID:
            raise _bad("--archive packs the release for Kaggle: give --kaggle-id OWNER/SLUG "
                       "(the default is a placeholder that cannot upload)")
        return self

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
            return _settings().validate_python(merged)
        except ValidationError as e:
            raise BuildError(_one_line(e)) from None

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
    if err["type"] == _BAD:  # the validators' own words name the flag
        return err["msg"]
    name, *rest = err["loc"] or ("settings",)
    where = f"--{str(name).replace('_', '-')}" + "".join(f"[{p}]" for p in rest)
    more = f" (and {e.error_count() - 1} more)" if e.error_count() > 1 else ""
    return f"{where}: {err['msg']}, got {err['input']!r}{more}"


