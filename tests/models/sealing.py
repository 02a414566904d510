"""Re-seal an edited model set (recompute its file hashes and manifest hash), for tests.

A test that edits a set and re-seals it checks what lies past the hashes: the schema, the value
checks and the consistency checks (a real user's edit would be refused by the hashes first).
"""

from __future__ import annotations

import json
from pathlib import Path

from hapticpose.estimation.learned.setfiles import hash_files, manifest_hash


def reseal(directory: Path, manifest: dict | None = None) -> dict:
    """Write ``manifest`` (default: the current one) with fresh ``files`` and ``sha256``."""
    d = Path(directory)
    m = manifest if manifest is not None else json.loads((d / "manifest.json").read_text())
    if isinstance(m, dict):
        m["files"] = hash_files(d)
        m["sha256"] = manifest_hash(m)
    (d / "manifest.json").write_text(json.dumps(m))
    return m
