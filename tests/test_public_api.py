"""The public API: light `import hapticpose`, exported names, the README snippet, provenance."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "gtsam", "mujoco", "dask")


def _run(code: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600, cwd=cwd, env=env)


def test_import_hapticpose_and_data_is_light():
    out = _run("import sys, hapticpose, hapticpose.data;"
               f"print([m for m in {HEAVY!r} if m in sys.modules])")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_every_exported_name_resolves_and_unknown_ones_fail():
    import hapticpose

    assert hapticpose.__all__ == ["__version__", *hapticpose._EXPORTS]
    for name in hapticpose.__all__:
        assert getattr(hapticpose, name) is not None, name
    assert "ModelSet" in dir(hapticpose)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        hapticpose.nope  # noqa: B018
    from hapticpose.estimation import filters, smoothers

    assert filters.ParticleFilter.__name__ == "ParticleFilter"
    assert smoothers.BatchSmoother.__name__ == "BatchSmoother"
    with pytest.raises(AttributeError):
        smoothers.nope  # noqa: B018


def readme_snippet(name: str) -> str:
    """The python block after ``<!-- snippet: name -->`` in README.md."""
    text = (ROOT / "README.md").read_text()
    found = re.search(rf"<!-- snippet: {re.escape(name)} -->\s*```python\n(.*?)```", text,
                      re.DOTALL)
    assert found, f"README.md has no snippet {name!r}"
    return found.group(1)


def test_readme_snippet_smooths_own_episodes(tmp_path):
    from hapticpose.data import EpisodeStore
    from hapticpose.estimation.training import TrainConfig, train
    from tests.models.synth import synthetic_episodes

    code = readme_snippet("smooth-own-episodes")
    assert len([line for line in code.splitlines() if line.strip()]) == 5
    models, _ = train(TrainConfig(features=7, observation="mlp", epochs=2, members=1,
                                  progress=False), episodes=synthetic_episodes(n=16, rows=30))
    models.save(tmp_path / "models" / "cyl30")
    own = synthetic_episodes(n=2, rows=25, seed=5, object_name="mine")
    EpisodeStore(tmp_path / "my_recordings").write(own)
    out = _run(code, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert sorted(line.split()[0] for line in lines) == sorted(ep.name for ep in own)
    for line in lines:  # "name [x y θ]": a finite pose near the synthetic workspace
        x, y, _ = (float(v) for v in line.split("[", 1)[1].rstrip("]").split())
        assert abs(x) < 100 and 50 < y < 250, line


def test_provenance_is_json_and_light():
    out = _run("import json, sys; from hapticpose.provenance import provenance;"
               "p = provenance(); print(json.dumps(p));"
               f"print([m for m in {HEAVY!r} if m in sys.modules])")
    assert out.returncode == 0, out.stderr
    first, heavy = out.stdout.strip().splitlines()
    p = json.loads(first)
    assert heavy == "[]"
    assert set(p) == {"versions", "commit", "python", "platform", "cpu"}
    assert p["versions"]["hapticpose"] and p["versions"]["numpy"] and p["versions"]["torch"]
    assert p["cpu"]["cores"] >= 1
    assert p["commit"] is None or re.fullmatch(r"[0-9a-f]{40}(\+dirty)?", p["commit"])
