"""Older model-set formats, read and converted: the one place a format change goes through.

Each format version ``v`` below the current one has a reader (its files into a `SetDocument`)
and a converter to ``v + 1`` in `CONVERTERS`; `read_document` chains them, so `ModelSet.load`
(read-only, in memory) and ``hapticpose models upgrade`` (to a new folder) convert the same way.
A converter changes the layout, never a value: an upgraded set predicts exactly what the old
one did. A later format adds its converter here, nowhere else.

Version 1 (written by ``hapticpose train`` before version 2): a manifest without hashes over
its JSON files or schema; components without ``format``/``version``/``layout``, whose configs
left some keys implicit: a raw-input Γ had no ``start_relative``, a local GP saved before its
``glance_input`` option fed the glance to the kernel, ``fit`` held an unused ``extra``.

Version 2: ensemble weights one state dict per member; version 3 stores every ensemble natively
batched (`hapticpose.estimation.learned.restack` stacks the members' arrays, values unchanged).
"""

from __future__ import annotations

import datetime
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from hapticpose.estimation.learned import schema
from hapticpose.estimation.learned.components import (
    COMPONENT_MANIFEST,
    WEIGHTS_FILE,
    ModelFileError,
    read_json,
)
from hapticpose.estimation.learned.setfiles import (
    CALIBRATION_NAME,
    COMPONENT_DIRS,
    ENVELOPE_NAME,
    MANIFEST_NAME,
    SetDocument,
    manifest_hash,
    read_manifest,
    read_v2,
    read_v3,
    write_document,
    write_set,
)


class UpgradeError(ModelFileError):
    """A model set that cannot be converted (or an upgrade asked to write over its input)."""


# --- version 1 --------------------------------------------------------------------------------

def read_v1(directory: Path, manifest: dict[str, Any]) -> SetDocument:
    """The files of a version-1 set (its component folders, calibration, envelope)."""
    d = Path(directory)
    doc = SetDocument(manifest=manifest, source_version=1)
    for name in COMPONENT_DIRS:
        cdir = d / name
        if not cdir.is_dir():
            continue
        mpath, wpath = cdir / COMPONENT_MANIFEST, cdir / WEIGHTS_FILE
        data = read_json(mpath)
        if not isinstance(data, dict):
            raise ModelFileError(f"{mpath}: expected a JSON object")
        if not wpath.is_file():
            raise ModelFileError(f"{wpath}: missing weights file")
        doc.components[name] = (data, wpath.read_bytes())
    for key, name in (("calibration", CALIBRATION_NAME), ("envelope", ENVELOPE_NAME)):
        if (d / name).is_file():
            doc.extras[key] = read_json(d / name)
    return doc


def _component_v1_to_v2(data: dict[str, Any], where: Path) -> dict[str, Any]:
    """A version-1 ``component.json`` with its implicit keys made explicit."""
    out = dict(data)
    out.update(format=schema.COMPONENT_FORMAT, version=2, layout="members")
    cfg = dict(out["config"]) if isinstance(out.get("config"), dict) else out.get("config")
    role, backend = data.get("role"), data.get("backend")
    if isinstance(cfg, dict):
        if isinstance(cfg.get("fit"), dict):
            cfg["fit"] = {k: v for k, v in cfg["fit"].items() if k != "extra"}
        if role == "observation" and backend in ("mlp", "lstm"):
            if "members" not in cfg:
                raise UpgradeError(f"{where}: a single-network Γ saved before ensembles (no "
                                   f"'members'), a format never released; retrain it")
            cfg.setdefault("start_relative", [])   # version 1 wrote it only when non-empty
        if role == "observation" and backend == "gp" and isinstance(cfg.get("gp"), dict):
            cfg["gp"] = {"glance_input": True} | cfg["gp"]   # the meaning before the option
    out["config"] = cfg
    return out


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def _v1_to_v2(doc: SetDocument, directory: Path) -> SetDocument:
    """Version 1 → 2: the manifest gains components, provenance and hashes; components keys."""
    from hapticpose.estimation.learned.setfiles import _version

    m = doc.manifest
    extras, dropped = _v1_extras(doc.extras)
    motion = m.get("motion_prior") if isinstance(m.get("motion_prior"), dict) else {}
    form = motion.get("form", "odometry")
    new = {
        "format": schema.MODELSET_FORMAT, "version": 2,
        "feature_set": m.get("feature_set"), "window": m.get("window"),
        "history": m.get("history"),
        "components": {
            "observation": {"dir": "observation", "backend": m.get("observation")},
            "critic": {"dir": "critic", "backend": "nll"},
            "transition": {"dir": "transition", "backend": m.get("transition")},
            "motion": {"dir": "motion", "backend": "odometry"} if form == "odometry" else None},
        "motion_prior": {"form": form, "calibration": motion.get("calibration"),
                         "base_var": motion.get("base_var")},
        "calibration": CALIBRATION_NAME if "calibration" in extras else None,
        "envelope": ENVELOPE_NAME if "envelope" in extras else None,
        "files": {},
        "provenance": {
            "hapticpose_version": str(m.get("hapticpose_version", "unknown")),
            "git_commit": None, "python_version": None,
            "torch_version": m.get("torch_version"), "numpy_version": None,
            "gtsam_version": None, "cpu": None, "platform": None, "created_utc": None},
        "upgraded": [{"from_version": 1, "to_version": 2,
                      "hapticpose_version": _version("hapticpose") or "unknown",
                      "utc": _now()} | ({"dropped": dropped} if dropped else {})],
        "base": None,
        "data": m.get("data", {}), "training": m.get("training", {}),
    }
    new["sha256"] = manifest_hash(new)
    components = {name: (_component_v1_to_v2(data, Path(directory) / name / COMPONENT_MANIFEST),
                         blob) for name, (data, blob) in doc.components.items()}
    return SetDocument(manifest=new, components=components, extras=extras,
                       source_version=doc.source_version)


def _v1_extras(extras: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
    """A version-1 set's extras without an envelope the current gate cannot read.

    Version 1 stored ``envelope.json`` as free JSON; a form other than `Envelope`'s is dropped
    (the set then gates only non-finite samples and time faults, with the usual warning) rather
    than carried into a set that every later load would refuse. Returns (extras, {file: why}).
    """
    from hapticpose.estimation.envelope import Envelope, EnvelopeError

    out, dropped = dict(extras), {}
    if "envelope" in out:
        try:
            Envelope.from_dict(out["envelope"])
        except EnvelopeError as exc:
            del out["envelope"]
            dropped[ENVELOPE_NAME] = str(exc)
    return out, dropped


# --- version 2 --------------------------------------------------------------------------------

def _component_v2_to_v3(data: Any, blob: bytes, where: Path) -> tuple[dict[str, Any], bytes]:
    """A version-2 component with its ensemble weights stacked into the batched layout."""
    import hashlib

    from safetensors.numpy import load, save

    from hapticpose.estimation.learned.restack import restack

    try:
        man = schema.validate(schema.ComponentManifestV2, data, str(where))
    except ValueError as exc:
        raise UpgradeError(str(exc)) from None
    try:
        arrays = restack(man.role, man.backend, load(blob))
    except ValueError as exc:
        raise UpgradeError(f"{where.parent / WEIGHTS_FILE}: {exc}") from None
    except Exception as exc:  # safetensors raises its own error types
        raise UpgradeError(f"{where}: unreadable weights ({exc})") from None
    new_blob = save(arrays)
    out = dict(data) | {"version": 3, "layout": "batched",
                        "weights": {"file": WEIGHTS_FILE,
                                    "sha256": hashlib.sha256(new_blob).hexdigest()}}
    return out, new_blob


def _v2_to_v3(doc: SetDocument, directory: Path) -> SetDocument:
    """Version 2 → 3: ensemble weights natively batched (`restack`); the manifest re-hashed."""
    from hapticpose.estimation.learned.setfiles import _version

    new = dict(doc.manifest) | {"version": 3, "files": {}}
    new["upgraded"] = list(doc.manifest.get("upgraded", [])) + [
        {"from_version": 2, "to_version": 3,
         "hapticpose_version": _version("hapticpose") or "unknown", "utc": _now()}]
    new.pop("sha256", None)
    new["sha256"] = manifest_hash(new)
    components = {name: _component_v2_to_v3(data, blob,
                                            Path(directory) / name / COMPONENT_MANIFEST)
                  for name, (data, blob) in doc.components.items()}
    return SetDocument(manifest=new, components=components, extras=dict(doc.extras),
                       source_version=doc.source_version)


#: version → reader of that version's files.
READERS: dict[int, Callable[[Path, dict[str, Any]], SetDocument]] = {1: read_v1, 2: read_v2,
                                                                     3: read_v3}
#: version v → converter of a version-v document to version v + 1.
CONVERTERS: dict[int, Callable[[SetDocument, Path], SetDocument]] = {1: _v1_to_v2, 2: _v2_to_v3}


def read_document(directory: Path) -> SetDocument:
    """Read a model set of any known version and convert it to the current one (in memory).

    Raises:
        ModelFileError: unreadable, of an unknown or newer version, or refused by the checks of
            its version (hashes, schema).
    """
    d = Path(directory)
    manifest = read_manifest(d)
    version = manifest.get("version")
    if type(version) is not int or version not in READERS:
        newer = type(version) is int and version > schema.FORMAT_VERSION
        raise ModelFileError(f"{d / MANIFEST_NAME}: model set version {version!r}; this "
                             f"hapticpose reads versions 1 to {schema.FORMAT_VERSION}"
                             + ("; upgrade hapticpose" if newer else ""))
    doc = READERS[version](d, manifest)
    while version < schema.FORMAT_VERSION:
        doc = CONVERTERS[version](doc, d)
        version += 1
    return doc


def _same_or_inside(a: Path, b: Path) -> bool:
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents or a in b.parents


def upgrade(source: str | Path, out: str | Path,
            calibrate_data: Sequence[str] | None = None,
            envelope_data: Sequence[str] | None = None,
            stream_data: Sequence[str] | None = None, seed: int = 0) -> dict[str, Any]:
    """Convert the model set at ``source`` to the current format at ``out``; ``source`` untouched.

    The converted set is loaded and checked before it is written, and read back after.

    Args:
        source: a model set of any known version.
        out: the new set's folder (absent, empty, or a model set to replace; not ``source``).
        calibrate_data: episodes to fit the estimators' calibration on
            (`hapticpose.estimation.calibration.fit_calibration`), when that module exists.
        envelope_data: where the set's own training episodes are: the training envelope
            (`hapticpose.estimation.envelope.fit_envelope`) is fitted on those of them the
            manifest's train role names (by content hash), for a set trained without one. It is
            fitted before the calibration, which gates with it.
        stream_data: where the set's own training episodes are: the stream Γ
            (`hapticpose.estimation.observation.stream`) is fitted on its train role and
            early-stopped on its validation role, found there by content hash, as ``train``
            fits it (``seed`` seeds it), for a set trained without one.
        seed: seeds the stream Γ's fit (used only with ``stream_data``).

    Returns:
        ``{"from_version", "to_version", "out", "sha256", "calibrated", "envelope_rows",
        "stream_observation", "dropped"}`` (the stream Γ's validation metrics or None; the
        older set's files this conversion left out, ``{name: why}``).

    Raises:
        UpgradeError: ``out`` is ``source`` or inside/around it, or calibration is unavailable.
        OutputPathError: ``out`` is empty, not writable, a file, a non-empty folder that is not
            a model set, or holds one of the data paths.
        ModelFileError: ``source`` is not a readable model set.
    """
    from hapticpose.data import check_output
    from hapticpose.estimation.models import ModelSet

    src, dst = Path(source), Path(out)
    if str(out).strip() and _same_or_inside(src, dst):
        raise UpgradeError(f"{dst}: the upgraded set must go to a new folder, not {src} or "
                           f"inside it (the source is never modified)")
    # Before anything is read or fitted (the envelope, the stream Γ, the calibration).
    check_output(out, kind="modelset", models=[src],
                 inputs=[*(calibrate_data or ()), *(envelope_data or ()), *(stream_data or ())])
    fit = None
    if calibrate_data:
        try:
            from hapticpose.estimation.calibration import fit_calibration as fit
        except ImportError:
            raise UpgradeError("--calibrate-data: not available (this hapticpose has no "
                               "hapticpose.estimation.calibration.fit_calibration)") from None
    doc = read_document(src)
    models = ModelSet.from_document(doc, src)      # every check before anything is written
    envelope_rows = None
    if envelope_data:
        models.envelope = _train_role_envelope(models, envelope_data, src)
        envelope_rows = int(models.envelope["info"]["rows"])
    stream_report = None
    if stream_data:
        stream_report = _fit_stream(models, stream_data, src, seed)
    if fit is not None or envelope_data or stream_data:
        if fit is not None:
            from hapticpose.data import load_episodes

            episodes = [ep for ep in load_episodes(list(calibrate_data)).episodes
                        if ep.pose is not None]
            if not episodes:
                raise UpgradeError(f"--calibrate-data: no episodes with a true pose below "
                                   f"{', '.join(calibrate_data)}")
            models.calibration = fit(models, episodes)
        models.manifest = dict(models.manifest) | {"upgraded": doc.manifest["upgraded"]}
        models.save(dst)
        manifest = models.manifest
    else:
        manifest = write_set(dst, lambda tmp: write_document(tmp, doc))
    ModelSet.load(dst)
    # only this run's conversions: a set upgraded earlier keeps its history in the manifest
    dropped = {name: why for step in doc.manifest.get("upgraded", [])
               if step.get("from_version", 0) >= doc.source_version
               for name, why in (step.get("dropped") or {}).items()}
    return {"from_version": doc.source_version, "to_version": schema.FORMAT_VERSION,
            "out": str(dst), "sha256": manifest["sha256"], "calibrated": fit is not None,
            "envelope_rows": envelope_rows, "stream_observation": stream_report,
            "dropped": dropped}


def _fit_stream(models: Any, paths: Sequence[str], source: Path, seed: int) -> dict[str, Any]:
    """Fit the stream Γ on the set's train role (validation role: early stopping) in place."""
    from hapticpose.estimation.training import fit_stream_gamma

    train = _role_episodes(models, paths, source, "train", "--stream-data", labelled=True)
    validation = _role_episodes(models, paths, source, "validation", "--stream-data",
                                labelled=True)
    return fit_stream_gamma(models, train, validation, seed=seed)


def _role_episodes(models: Any, paths: Sequence[str], source: Path, role: str, option: str,
                   *, labelled: bool = False, noun: str | None = None) -> list:
    """The episodes of the set's ``role`` found below ``paths`` by content hash.

    With a true pose, when ``labelled``; one-line errors name ``option`` and the episodes as
    ``noun``.
    """
    from hapticpose.data import load_episodes

    noun = noun or role
    wanted = set(((models.manifest.get("data") or {}).get("roles") or {}).get(role) or ())
    if not wanted:
        raise UpgradeError(f"{source / MANIFEST_NAME}: records no {role} role (episode "
                           f"hashes), so {option} cannot tell its {noun} episodes")
    episodes = [ep for ep in load_episodes(list(paths), progress=False).episodes
                if ep.content_hash in wanted and (ep.pose is not None or not labelled)]
    if not episodes:
        raise UpgradeError(f"{option}: none of the set's {len(wanted)} {noun} episodes is "
                           f"below {', '.join(map(str, paths))}")
    return episodes


def _train_role_envelope(models: Any, paths: Sequence[str], source: Path) -> dict[str, Any]:
    """The envelope of the set's train-role episodes found below ``paths``."""
    from hapticpose.estimation.envelope import fit_envelope

    return fit_envelope(_role_episodes(models, paths, source, "train", "--envelope-data",
                                       noun="training"))
