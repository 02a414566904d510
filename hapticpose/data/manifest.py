"""Validated shapes of the episode store's JSON: the manifest and each episode's metadata.

pydantic models (imported only when a store is read or written, so ``import hapticpose.data``
stays light). A wrong shape is one `DatasetError` naming the file and the key
(``episodes[3].file``); a manifest entry's file is a relative path inside the store, checked
lexically here and against symlinks by `EpisodeStore`.
"""

from __future__ import annotations

import json
from pathlib import Path, PurePosixPath
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StrictInt,
    StrictStr,
    ValidationError,
    field_validator,
)

from hapticpose.data.episode import END_REASONS
from hapticpose.data.errors import DatasetError
from hapticpose.data.limits import MAX_ROWS
from hapticpose.data.store import EPISODE_SUFFIX, STORE_FORMAT, STORE_VERSION
from hapticpose.errors import printable


def check_relative_file(value: str) -> str:
    """A manifest file entry: relative POSIX path, no ``..``/``.``/empty parts, ``.npz``.

    Purely lexical, so a refused entry says nothing about what exists outside the store.

    Raises:
        ValueError: the path is absolute, climbs out, or is not an episode file name.
    """
    if not value or "\\" in value or "\x00" in value:
        raise ValueError("must be a relative path with '/' separators")
    p = PurePosixPath(value)
    if p.is_absolute() or value.startswith("~") or (len(value) > 1 and value[1] == ":"):
        raise ValueError("must be relative to the store, not absolute")
    if any(part in ("", ".", "..") for part in value.split("/")):
        raise ValueError("must not contain '..', '.' or empty parts")
    if p.suffix != EPISODE_SUFFIX:
        raise ValueError(f"must name a {EPISODE_SUFFIX} file")
    return value


class _Model(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class StoreEntry(_Model):
    """One episode of the manifest (``file`` relative to the store directory)."""

    file: StrictStr
    name: StrictStr
    object: StrictStr
    end_reason: Literal[END_REASONS] = "unknown"  # type: ignore[valid-type]
    settings: dict[str, float] = Field(default_factory=dict)
    source: StrictStr = ""
    content_hash: StrictStr = ""
    plan: StrictStr | None = None
    rows: StrictInt = Field(ge=1, le=MAX_ROWS)

    @field_validator("file")
    @classmethod
    def _relative(cls, value: str) -> str:
        return check_relative_file(value)


class StoreManifest(_Model):
    """``manifest.json`` of an episode store."""

    format: Literal[STORE_FORMAT]  # type: ignore[valid-type]
    version: StrictInt = Field(ge=1, le=STORE_VERSION)
    episodes: list[StoreEntry]

    @field_validator("episodes")
    @classmethod
    def _unique_files(cls, value: list[StoreEntry]) -> list[StoreEntry]:
        seen: dict[str, int] = {}
        for i, e in enumerate(value):
            if e.file in seen:
                raise ValueError(f"entry {i} names the same file as entry {seen[e.file]} "
                                 f"({e.file})")
            seen[e.file] = i
        return value


class EpisodeMetadata(_Model):
    """``metadata_json`` of one episode ``.npz``: its identity and the table's column blocks."""

    name: StrictStr
    object: StrictStr
    end_reason: Literal[END_REASONS] = "unknown"  # type: ignore[valid-type]
    settings: dict[str, float] = Field(default_factory=dict)
    content_hash: StrictStr = ""
    plan: StrictStr | None = None
    columns: list[tuple[StrictStr, StrictInt]] = Field(min_length=1)


def _where(loc: tuple[Any, ...]) -> str:
    out = ""
    for part in loc:
        name = printable(part)
        out += f"[{name}]" if isinstance(part, int) else (f".{name}" if out else name)
    return out or "(top level)"


def one_line(exc: ValidationError, path: str) -> DatasetError:
    """The first validation error as a `DatasetError` naming the file and the key."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    more = f" (and {len(errors) - 1} more problems)" if len(errors) > 1 else ""
    msg = first["msg"].removeprefix("Value error, ")
    return DatasetError(f"key {_where(tuple(first['loc']))}: {msg}{more}", path=path)


def parse_manifest(text: str | bytes, path: str) -> StoreManifest:
    """Parse and validate a store manifest.

    Raises:
        DatasetError: not JSON, not a store manifest, a newer version, or a wrong shape.
    """
    try:
        raw = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(f"manifest is not valid JSON ({exc})", path=path) from None
    if not isinstance(raw, dict):
        raise DatasetError(f"manifest must be a JSON object, got {type(raw).__name__}",
                           path=path)
    if raw.get("format") != STORE_FORMAT:
        raise DatasetError(f"not a hapticpose episode store (key format must be "
                           f"{STORE_FORMAT!r})", path=path)
    version = raw.get("version")
    if isinstance(version, int) and version > STORE_VERSION:
        raise DatasetError(f"store version {version} is newer than this hapticpose supports "
                           f"({STORE_VERSION})", path=path)
    try:
        return StoreManifest.model_validate(raw)
    except ValidationError as exc:
        raise one_line(exc, path) from None


def parse_metadata(text: str, path: str) -> EpisodeMetadata:
    """Parse and validate one episode file's metadata JSON.

    Raises:
        DatasetError: not JSON or a wrong shape (naming the key).
    """
    try:
        raw = json.loads(text)
    except (json.JSONDecodeError, TypeError) as exc:
        raise DatasetError(f"corrupt episode metadata ({exc})", path=path) from None
    try:
        return EpisodeMetadata.model_validate(raw)
    except ValidationError as exc:
        err = one_line(exc, path)
        raise DatasetError(f"episode metadata {err.reason}", path=path) from None


def resolve_inside(root: Path, relative: str, where: str, manifest_path: str) -> Path:
    """``root / relative`` with symlinks resolved, refused unless it stays inside ``root``.

    The same message whatever the target is, so a refused entry reveals nothing about it.

    Raises:
        DatasetError: the path resolves outside the store.
    """
    base = root.resolve()
    target = (base / relative).resolve()
    if not target.is_relative_to(base):
        raise DatasetError(f"key {where}: {relative!r} resolves outside the store (refused)",
                           path=manifest_path)
    return target
