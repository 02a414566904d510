"""``hapticpose export``: estimates as TUM trajectories (for evo) or MCAP files (for Foxglove).

Reads an estimate npz (``hapticpose estimate``: ``source``, ``offsets``, ``time``, ``mean``,
``cov``, optional ``truth``) or a smooth npz (``hapticpose smooth``: one episode, no offsets) and
writes one file per episode, ``{e:04d}_{stem}`` (e = the episode's index in the npz, stem = its
source file name without extension):

- ``tum``: ``{e:04d}_{stem}.tum`` with lines ``t x y z qx qy qz qw`` (seconds, metres, the
  quaternion of θ about z) and, where the truth is known, ``{e:04d}_{stem}.truth.tum``.
- ``mcap``: ``{e:04d}_{stem}.mcap`` with the typed ROS 2 messages of `hapticpose.data.mcap_bag`;
  the joint states and haptic samples come from the source episodes, which must still exist.

A top-level module: it joins the data layer (files, messages) with the driver tables (servo
resolution for joint angles in radians).
"""

from __future__ import annotations

import io
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hapticpose.data import ros2_msgs as msgs
from hapticpose.data.store import atomic_write_bytes
from hapticpose.errors import HapticposeError

FORMATS = ("tum", "mcap")
#: Servo whose resolution turns normalised positions into radians unless told otherwise
#: (the X-series servo of the rig configs and emulators).
DEFAULT_SERVO = "XM430-W350"


class ExportError(HapticposeError):
    """The estimate file, a source episode or the output folder is not usable."""


@dataclass(frozen=True)
class ExportConfig:
    """Options of ``hapticpose export``.

    Attributes:
        estimate: the estimate (or smooth) npz.
        format: ``tum`` or ``mcap``.
        out: output directory (created).
        servo: Dynamixel model name whose resolution maps normalised q to radians (mcap).
        overwrite: replace files of the same names from an earlier export.
    """

    estimate: str
    format: str
    out: str
    servo: str = DEFAULT_SERVO
    overwrite: bool = False


@dataclass(frozen=True)
class EstimateArrays:
    """An estimate npz, checked, with per-episode row ranges.

    Attributes:
        source: (E,) source episode paths (or names when an episode had no file).
        offsets: (E+1,) row offsets; rows ``offsets[e]:offsets[e+1]`` are episode e.
        time: (N,) s, each row's episode time.
        mean: (N, 3) ``[x_mm, y_mm, θ_rad]``.
        cov: (N, 3, 3).
        truth: (N, 3) with NaN rows where unknown, or ``None``.
    """

    source: tuple[str, ...]
    offsets: np.ndarray
    time: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    truth: np.ndarray | None

    def rows(self, e: int) -> slice:
        """Row slice of episode ``e``."""
        return slice(int(self.offsets[e]), int(self.offsets[e + 1]))

    def stem(self, e: int) -> str:
        """``{e:04d}_{stem}``: the output file name of episode ``e`` without suffix."""
        return f"{e:04d}_{Path(self.source[e]).stem}"


def read_estimate_npz(path: str | Path) -> EstimateArrays:
    """Read and check an estimate or smooth npz (never unpickles).

    Raises:
        ExportError: missing file or key, wrong shapes, non-finite means (names file and key).
    """
    p = Path(path)
    if not p.is_file():
        raise ExportError(f"{p}: no such estimate file")
    try:
        with np.load(p, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ExportError(f"{p}: not a readable npz ({exc})") from None
    for key in ("source", "time", "mean", "cov"):
        if key not in arrays:
            raise ExportError(f"{p}: no {key!r} array (is this an estimate npz?)")
    mean, cov, t = arrays["mean"], arrays["cov"], arrays["time"]
    n = len(mean)
    if mean.shape != (n, 3) or cov.shape != (n, 3, 3) or t.shape != (n,):
        raise ExportError(f"{p}: mean {mean.shape}, cov {cov.shape}, time {t.shape} do not fit "
                          f"(N, 3), (N, 3, 3), (N,)")
    source = arrays["source"]
    if source.ndim == 0:  # a smooth npz: one episode
        sources, offsets = (str(source),), np.array([0, n], dtype=np.int64)
    else:
        sources = tuple(str(s) for s in source)
        if "offsets" not in arrays:
            raise ExportError(f"{p}: no 'offsets' array for {len(sources)} episodes")
        offsets = arrays["offsets"].astype(np.int64)
    if (offsets.shape != (len(sources) + 1,) or offsets[0] != 0 or offsets[-1] != n
            or (np.diff(offsets) < 1).any()):
        raise ExportError(f"{p}: offsets {offsets.tolist()[:5]}... do not split {n} rows into "
                          f"{len(sources)} episodes")
    for key, arr in (("time", t), ("mean", mean), ("cov", cov)):
        if not np.isfinite(arr).all():
            row = int(np.argwhere(~np.isfinite(arr.reshape(n, -1)))[0][0])
            raise ExportError(f"{p}: {key!r} row {row} is not finite")
    truth = arrays.get("truth")
    if truth is not None and truth.shape != (n, 3):
        raise ExportError(f"{p}: truth has shape {truth.shape}, expected ({n}, 3)")
    return EstimateArrays(sources, offsets, t.astype(np.float64), mean.astype(np.float64),
                          cov.astype(np.float64),
                          None if truth is None else truth.astype(np.float64))


def tum_text(time_s: np.ndarray, pose_mm_rad: np.ndarray) -> str:
    """TUM trajectory text: one ``t x y z qx qy qz qw`` line per row (s, m, unit quaternion).

    Args:
        time_s: (T,) seconds.
        pose_mm_rad: (T, 3) ``[x_mm, y_mm, θ_rad]``.
    """
    cols = msgs.pose_columns(pose_mm_rad)
    table = np.column_stack([time_s, cols["position"], cols["orientation"]])
    buf = io.StringIO()
    # 17 significant digits: the file reads back to the same doubles.
    np.savetxt(buf, table, fmt="%.17g", delimiter=" ")
    return buf.getvalue()


def _prepare_out(out: Path, names: list[str], overwrite: bool) -> None:
    """Check the output folder before any work: a writable directory without the targets."""
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: --out must be a directory, this is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out, prefix=".probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ExportError(f"{out}: cannot write here ({exc.strerror})") from None
    if not overwrite:
        clash = [n for n in names if (out / n).exists()]
        if clash:
            raise ExportError(f"{out / clash[0]}: exists already ({len(clash)} of the output "
                              f"files do); pass --overwrite or choose another --out")


def joint_rad_per_unit(servo: str) -> tuple[float, float]:
    """(2,) radians per normalised actuator unit of two servos of model ``servo``."""
    from hapticpose.drivers.dynamixel.tables import MODELS_BY_NAME, radians_per_normalised_unit

    if servo not in MODELS_BY_NAME:
        raise ExportError(f"unknown servo model {servo!r}; valid: {', '.join(MODELS_BY_NAME)}")
    r = radians_per_normalised_unit(MODELS_BY_NAME[servo])
    return (r, r)


def export(cfg: ExportConfig, on_file=None) -> dict:  # noqa: ANN001
    """Export every episode of ``cfg.estimate`` (module docstring: formats).

    Args:
        cfg: the options.
        on_file: called with each written path (progress).

    Returns:
        ``{"episodes", "rows", "files": [paths], "out"}``.

    Raises:
        ExportError: bad estimate file, missing or mismatching source episode, unusable --out.
    """
    if cfg.format not in FORMATS:
        raise ExportError(f"unknown format {cfg.format!r}; valid: {', '.join(FORMATS)}")
    est = read_estimate_npz(cfg.estimate)
    out = Path(cfg.out)
    n_ep = len(est.source)
    has_truth = [est.truth is not None and np.isfinite(est.truth[est.rows(e)]).all()
                 for e in range(n_ep)]
    if cfg.format == "tum":
        names = [f"{est.stem(e)}.tum" for e in range(n_ep)]
        names += [f"{est.stem(e)}.truth.tum" for e in range(n_ep) if has_truth[e]]
    else:
        names = [f"{est.stem(e)}.mcap" for e in range(n_ep)]
        scale = joint_rad_per_unit(cfg.servo)
        missing = [s for s in est.source if not Path(s).is_file()]
        if missing:
            raise ExportError(f"{missing[0]}: source episode not found ({len(missing)} of "
                              f"{n_ep} missing); the MCAP export reads the features from it")
    _prepare_out(out, names, cfg.overwrite)
    written: list[str] = []

    def put(name: str, data: bytes) -> None:
        atomic_write_bytes(out / name, data)
        written.append(str(out / name))
        if on_file is not None:
            on_file(out / name)

    for e in range(n_ep):
        rows = est.rows(e)
        if cfg.format == "tum":
            put(f"{est.stem(e)}.tum", tum_text(est.time[rows], est.mean[rows]).encode())
            if has_truth[e]:
                put(f"{est.stem(e)}.truth.tum",
                    tum_text(est.time[rows], est.truth[rows]).encode())
            continue
        from hapticpose.data.loader import read_any_episode
        from hapticpose.data.mcap_bag import episode_mcap_bytes

        source = est.source[e]
        ep = read_any_episode(Path(source))
        if len(ep) != rows.stop - rows.start:
            raise ExportError(f"{source}: has {len(ep)} rows, the estimate has "
                              f"{rows.stop - rows.start} for episode {e}")
        if not np.allclose(ep.time, est.time[rows], rtol=0, atol=1e-6):
            raise ExportError(f"{source}: row times differ from the estimate's (episode {e})")
        put(f"{est.stem(e)}.mcap",
            episode_mcap_bytes(ep, scale, (est.mean[rows], est.cov[rows]),
                               {"estimate_file": str(Path(cfg.estimate).absolute()),
                                "servo": cfg.servo}))
    return {"episodes": n_ep, "rows": int(est.offsets[-1]), "files": written, "out": str(out),
            "format": cfg.format}
