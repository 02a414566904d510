"""Version 2's per-member weights → version 3's batched arrays (used by `upgrade` only).

Version 2 saved one state dict per ensemble member (``nn.Linear`` weights (out, in), the
standardisation buffers in every member); version 3 saves one batched module: linear weights
(E, in, out), biases (E, 1, out), LSTM weights (E, 4H, ·), the standardisation once as the
input layer's buffers. Only the layout changes: every value is copied as it is.
"""

from __future__ import annotations

import re

import numpy as np

#: version-2 member buffer → version-3 name under ``net.``, per component kind.
_WINDOW_BUFFERS = {"columns": "input.columns", "in_mean": "input.mean",
                   "in_scale": "input.scale", "extra_mean": "extra.mean",
                   "extra_scale": "extra.scale"}
_DELTA_BUFFERS = {k: f"input.{k}" for k in ("columns", "diff_mean", "diff_scale", "cur_mean",
                                             "cur_scale", "act_mean", "act_scale")}
_LSTM_DELTA_BUFFERS = {"s_" + k: v for k, v in _DELTA_BUFFERS.items()}


def _members(arrays: dict[str, np.ndarray], prefix: str) -> list[dict[str, np.ndarray]]:
    """The member state dicts under ``prefix`` + ``{i}.`` (``{i}`` 0, 1, …), or ``[]``."""
    found: dict[int, dict[str, np.ndarray]] = {}
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.(.+)$")
    for key, value in arrays.items():
        m = pattern.match(key)
        if m:
            found.setdefault(int(m.group(1)), {})[m.group(2)] = value
    if sorted(found) != list(range(len(found))):
        raise ValueError(f"members {sorted(found)} under {prefix!r} are not numbered 0…E−1")
    return [found[i] for i in range(len(found))]


def stack_members(members: list[dict[str, np.ndarray]], buffers: dict[str, str]
                  ) -> dict[str, np.ndarray]:
    """Member state dicts (``body.{j}`` Linear layers, optional ``lstm.``) → batched arrays.

    Raises:
        ValueError: no members, members whose standardisation differs (never written by
            hapticpose: they were fitted on the same rows), or an array of unknown role.
    """
    if not members:
        raise ValueError("no ensemble members")
    first, out = members[0], {}
    for old, new in buffers.items():
        if old not in first:
            continue
        if any(old not in m or not np.array_equal(m[old], first[old]) for m in members):
            raise ValueError(f"the members' {old!r} differ (one standardisation per ensemble)")
        out[new] = first[old]
    body = sorted({int(k.split(".")[1]) for k in first if k.startswith("body.")})
    for k, j in enumerate(body):
        out[f"head.layers.{k}.weight"] = np.stack([m[f"body.{j}.weight"].T for m in members])
        out[f"head.layers.{k}.bias"] = np.stack([m[f"body.{j}.bias"][None] for m in members])
    for key in first:
        if key.startswith("lstm."):
            out[key] = np.stack([m[key] for m in members])
    known = set(buffers) | {k for k in first if k.startswith(("body.", "lstm."))}
    unknown = sorted(set().union(*members) - known)
    if unknown:
        raise ValueError(f"unknown member array {unknown[0]!r}")
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def restack(role: str, backend: str, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A version-2 component's arrays in version 3's batched layout (GP arrays unchanged).

    Raises:
        ValueError: arrays that do not have the version-2 layout of ``role`` / ``backend``.
    """
    if backend == "gp":
        return dict(arrays)
    if role == "observation":
        prefix, members, buffers = "net.members.", _members(arrays, "net.members."), \
            _WINDOW_BUFFERS
    elif role == "transition":
        prefix, members = "m", _members(arrays, "m")
        buffers = _LSTM_DELTA_BUFFERS if backend == "lstm" else _DELTA_BUFFERS
    elif role in ("critic", "motion"):
        prefix = "net."
        members = [{k[4:]: v for k, v in arrays.items() if k.startswith(prefix)}]
        buffers = _WINDOW_BUFFERS if role == "critic" else _DELTA_BUFFERS
    else:
        raise ValueError(f"unknown role {role!r}")
    if role == "transition":
        rest = {k: v for k, v in arrays.items() if not re.match(r"m\d+\.", k)}
    else:
        rest = {k: v for k, v in arrays.items() if not k.startswith(prefix)}
    return rest | {f"net.{k}": v for k, v in stack_members(members, buffers).items()}
