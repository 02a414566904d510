"""`SimHand`: the MuJoCo two-finger underactuated hand behind the `Hand` interface.

One control step is ``control_period_s`` of simulated time (10 Hz). Actions are set-point
increments in the published data's action units: the servo set-point moves by
``setpoint_per_action × action`` (0.08, fitted on the published cyl30 set-points). Features come
out in the published units: normalised servo positions (quantised, sometimes stale), servo load
units with opposite signs per finger, FlX counts relative to the open-hand baseline.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from hapticpose.drivers.base import EpisodeEnded, Hand, HapticSample
from hapticpose.drivers.sim.fsr import FlxSensor, FsrConfig, play_operator
from hapticpose.drivers.sim.objects import object_spec, scene_xml
from hapticpose.errors import HapticposeError


class SimulationError(HapticposeError):
    """The simulator could not do what was asked (unstable physics, grasp impossible)."""


@dataclass(frozen=True)
class SimConfig:
    """Parameters of `SimHand` (sources in ``assets/README.md``).

    Attributes:
        control_period_s: simulated time per control step (10 Hz).
        setpoint_per_action: normalised set-point change per action unit (published: 0.0801).
        tendon_m_per_unit: metres of tendon wound per normalised servo unit.
        q_offset: (2,) normalised servo position at which each tendon is just taut.
        q_quantum: servo position resolution, normalised (published: 3.256e-4).
        stale_probability: chance a step repeats the previous servo reading (published: 11.8%).
        load_units_per_newton: servo load units per newton of tendon tension.
        load_sign: (2,) sign of each finger's load (the published fingers are opposite).
        load_noise_units: std of the servo load noise, units.
        load_hysteresis_units: half-width of the gearbox friction play on the load, units.
        closing_load_units: grasp closes until both |loads| reach this (published: 80).
        overload_units: |load| at which the rig stops the episode (``load``).
        tendon_offset_std: std of the per-grasp change of ``q_offset`` (tendon slack), normalised.
        grasp_rate: normalised set-point increase per control step near the closing load.
        grasp_rate_fast: the same while the load is below ``grasp_slow_below × closing load``.
        grasp_slow_below: fraction of the closing load where closing slows down.
        grasp_speed_spread: relative std of each finger's closing speed, drawn per grasp.
        grasp_max_steps: give up closing after this many control steps.
        settle_steps: control steps after the grasp before the episode starts (not logged).
        grasp_attempts: re-try a failed grasp this often before raising.
        pose_noise_mm: std of the object's placement (x, y) before the grasp, mm.
        theta_noise_rad: std of the object's placement angle, rad.
        workspace_x_mm: (lo, hi) object x outside which the object counts as dropped.
        workspace_y_mm: (lo, hi) object y outside which the object counts as dropped.
        drop_contact_lost_s: the object touched by fewer than both fingers this long counts as
            a drop (checked within the control step, so the final row is taken as the object
            starts to fall, like the rig's: published last-step jump of a drop about 7 mm).
        drop_check_period_s: how often within a control step the drop condition is checked.
        grasp_damping: object joint damping while the object is handed over (before the grasp).
        fsr: FlX sensor parameters.
    """

    control_period_s: float = 0.1
    setpoint_per_action: float = 0.08
    tendon_m_per_unit: float = 0.043
    q_offset: tuple[float, float] = (0.094, 0.094)
    q_quantum: float = 3.256e-4
    stale_probability: float = 0.118
    load_units_per_newton: float = 4.0
    load_sign: tuple[float, float] = (-1.0, 1.0)
    load_noise_units: float = 2.0
    load_hysteresis_units: float = 5.0
    closing_load_units: float = 80.0
    overload_units: float = 175.0
    tendon_offset_std: float = 0.015
    grasp_rate: float = 0.0016
    grasp_rate_fast: float = 0.006
    grasp_slow_below: float = 0.5
    grasp_speed_spread: float = 0.06
    grasp_max_steps: int = 400
    settle_steps: int = 5
    grasp_attempts: int = 5
    pose_noise_mm: float = 2.5
    theta_noise_rad: float = 0.05
    workspace_x_mm: tuple[float, float] = (-100.0, 100.0)
    workspace_y_mm: tuple[float, float] = (60.0, 190.0)
    drop_contact_lost_s: float = 0.06
    drop_check_period_s: float = 0.008
    grasp_damping: float = 3.0
    fsr: FsrConfig = field(default_factory=FsrConfig)


def servo_position(spool_m: np.ndarray, q_offset: np.ndarray,
                   tendon_m_per_unit: float) -> np.ndarray:
    """(2,) normalised servo positions (unquantised) from spool travel (2,), metres.

    ``q_offset`` (2,) is the servo position at which each tendon is just taut.
    """
    return np.asarray(q_offset) + np.asarray(spool_m) / tendon_m_per_unit


def spool_command(setpoint: np.ndarray, q_offset: np.ndarray,
                  tendon_m_per_unit: float) -> np.ndarray:
    """(2,) spool position command, metres, from normalised set-points (2,) (`servo_position`⁻¹)."""
    return (np.asarray(setpoint) - np.asarray(q_offset)) * tendon_m_per_unit


def quantise(value: np.ndarray, quantum: float) -> np.ndarray:
    """Round to a multiple of ``quantum`` (servo encoder resolution)."""
    return np.round(np.asarray(value) / quantum) * quantum


def _taut_proximal_angle(model, finger: int) -> float:  # noqa: ANN001
    """Proximal angle (rad) at which the tendon is just taut (spool at 0, distal at 0)."""
    tid = model.tendon(f"f{finger}_tendon").id
    prox = model.joint(f"f{finger}_proximal").id
    adr, num = model.tendon_adr[tid], model.tendon_num[tid]
    coef = {int(model.wrap_objid[k]): float(model.wrap_prm[k]) for k in range(adr, adr + num)}
    return float(model.tendon_range[tid, 1] / coef[prox])


class SimHand(Hand):
    """The simulated hand holding one of the paper's objects.

    Args:
        object_name: a name of `hapticpose.drivers.sim.objects.OBJECTS` (``cyl30``, ...).
        seed: seeds everything random (placement, sensor spread, noise); same seed and actions →
            the same episode, bit for bit.
        config: parameters; `SimConfig()` when ``None``.
    """

    def __init__(self, object_name: str, seed: int, config: SimConfig | None = None):
        self.config = config or SimConfig()
        self.spec = object_spec(object_name)
        self.object_name = object_name
        self.rng = np.random.default_rng(seed)
        # The scene compiles the object's mass from a density (no post-hoc scaling, which would
        # leave the solver's derived constants stale).
        self.model = mujoco.MjModel.from_xml_string(scene_xml(self.spec))
        self.data = mujoco.MjData(self.model)
        self._substeps = int(round(self.config.control_period_s / self.model.opt.timestep))
        if self._substeps < 1:
            raise SimulationError("control_period_s is shorter than the MuJoCo timestep")
        self._check_substeps = max(1, int(round(self.config.drop_check_period_s
                                                / self.model.opt.timestep)))
        self._gravity = self.model.opt.gravity.copy()
        m = self.model
        obj_joints = ("object_x", "object_y", "object_theta")
        self._obj_qadr = np.array([m.joint(n).qposadr[0] for n in obj_joints])
        self._obj_dadr = np.array([m.joint(n).dofadr[0] for n in obj_joints])
        self._obj_damping = m.dof_damping[self._obj_dadr].copy()
        self._spool_qadr = np.array([m.joint(f"f{i}_spool").qposadr[0] for i in (1, 2)])
        self._rest_qadr = np.array([m.joint(f"f{i}_proximal").qposadr[0] for i in (1, 2)])
        self._rest_qpos = np.array([_taut_proximal_angle(m, i) for i in (1, 2)])
        self._pad_qadr = np.array([m.joint(f"f{i}_pad").qposadr[0] for i in (1, 2)])
        obj_body = m.body("object").id
        self._object_geoms = np.flatnonzero(m.geom_bodyid == obj_body)
        finger_bodies = [[m.body(f"f{i}_{p}").id for p in ("proximal", "distal", "pad")]
                         for i in (1, 2)]
        self._finger_of_geom = np.zeros(m.ngeom, dtype=np.int64)
        for k, bodies in enumerate(finger_bodies, 1):
            self._finger_of_geom[np.isin(m.geom_bodyid, bodies)] = k
        self._finger_of_geom_list = self._finger_of_geom.tolist()
        self.sensor = FlxSensor(self.config.fsr, self.rng)
        self._q_offset = np.asarray(self.config.q_offset, dtype=np.float64).copy()
        self._setpoint = self._q_offset.copy()
        self._sample: HapticSample | None = None
        self._ended: str | None = "ok"
        self._time = 0.0
        self._steps = 0
        self._substeps_done = 0
        self._lost_s = 0.0
        self._theta_ref = 0.0
        self._load_state = np.zeros(2)
        self._last_q = np.zeros(2)
        self._last_load = np.zeros(2)

    # ----------------------------------------------------------------------------- physics
    def _step(self, n: int, check: bool = True) -> None:
        mujoco.mj_step(self.model, self.data, nstep=n)
        if check:
            self._check_warnings()

    def _check_warnings(self) -> None:
        # The counters are cumulative, so one check after a batch of steps sees every warning.
        bad = [(mujoco.mjtWarning(i).name, w.number)
               for i, w in enumerate(self.data.warning) if w.number]
        if bad:
            raise SimulationError(f"MuJoCo warnings in scene {self.object_name!r}: {bad}")

    def _set_ctrl(self) -> None:
        lo, hi = self.model.actuator_ctrlrange[:, 0], self.model.actuator_ctrlrange[:, 1]
        per_unit = self.config.tendon_m_per_unit
        self.data.ctrl[:] = np.clip(spool_command(self._setpoint, self._q_offset, per_unit), lo, hi)
        # Set-points beyond the actuator range are held where the servo can go.
        self._setpoint = servo_position(self.data.ctrl[:2], self._q_offset, per_unit)

    def tension_n(self) -> np.ndarray:
        """(2,) servo tendon tensions, N (noise-free actuator forces)."""
        return np.abs(self.data.actuator_force[:2].copy())

    def pad_deflection_rad(self) -> np.ndarray:
        """(2,) FlX pad-hinge deflections, rad (noise-free)."""
        return self.data.qpos[self._pad_qadr].copy()

    def finger_contacts(self) -> np.ndarray:
        """(2,) bool: does the object touch finger 1 / finger 2 now."""
        n = self.data.ncon
        if n == 0:
            return np.zeros(2, dtype=bool)
        # Every contact pairs an object geom (finger 0 in the table) with a hand geom (the hand
        # never collides with itself), so the fingers touched are the table's values.
        f = self._finger_of_geom[self.data.contact.geom[:n]]
        return np.array([(f == 1).any(), (f == 2).any()])

    def _both_fingers_touch(self) -> bool:
        # `finger_contacts().all()` without numpy's per-call overhead (checked many times a step).
        n = self.data.ncon
        touched = set(self._finger_of_geom_list[k] for k in
                      self.data.contact.geom[:n].ravel().tolist()) if n else set()
        return 1 in touched and 2 in touched

    def object_pose_world(self) -> np.ndarray:
        """(3,) object pose in the world frame ``[x_mm, y_mm, theta_rad]`` (θ not re-referenced)."""
        q = self.data.qpos[self._obj_qadr]
        return np.array([q[0] * 1000.0, q[1] * 1000.0, q[2]])

    # ----------------------------------------------------------------------------- sensing
    def _measure(self) -> HapticSample:
        cfg = self.config
        spool = self.data.qpos[self._spool_qadr]
        q = quantise(servo_position(spool, self._q_offset, cfg.tendon_m_per_unit), cfg.q_quantum)
        tension_units = self.tension_n() * cfg.load_units_per_newton
        self._load_state = play_operator(self._load_state, tension_units, cfg.load_hysteresis_units)
        load = np.round(np.asarray(cfg.load_sign) * (self._load_state
                        + self.rng.normal(0.0, cfg.load_noise_units, 2)))
        stale = self.rng.random() < cfg.stale_probability
        if stale and self._sample is not None:
            q, load = self._last_q, self._last_load
        self._last_q, self._last_load = q, load
        force = self.sensor.read(self.pad_deflection_rad())
        return HapticSample(time=self._time, q=q, load=load, force=force)

    # ----------------------------------------------------------------------------- Hand API
    def grasp(self) -> HapticSample:
        """Hand the object over, close to the closing load, settle; start an episode at time 0.

        Raises:
            SimulationError: no stable grasp after ``grasp_attempts`` tries.
        """
        cfg = self.config
        for _attempt in range(cfg.grasp_attempts):
            if self._try_grasp():
                self._ended = None
                self._time = 0.0
                self._steps = 0
                self._substeps_done = 0
                self._lost_s = 0.0
                theta = float(self.data.qpos[self._obj_qadr[2]])
                self._theta_ref = theta if self.spec.theta_relative else 0.0
                self._sample = None
                self._sample = self._measure()
                return self._sample
        raise SimulationError(
            f"could not grasp {self.object_name!r} in {cfg.grasp_attempts} attempts")

    def _try_grasp(self) -> bool:
        cfg, m, d = self.config, self.model, self.data
        mujoco.mj_resetData(m, d)
        pose = np.array([self.rng.normal(0.0, cfg.pose_noise_mm) / 1000.0,
                         (self.spec.grasp_y_mm + self.rng.normal(0.0, cfg.pose_noise_mm)) / 1000.0,
                         self.spec.theta0_rad + self.rng.normal(0.0, cfg.theta_noise_rad)])
        d.qpos[self._obj_qadr] = pose
        # Start from the taut open posture (the tendon limit holds the proximal links there).
        d.qpos[self._rest_qadr] = self._rest_qpos
        m.opt.gravity[:] = 0.0
        m.dof_damping[self._obj_dadr] = cfg.grasp_damping
        # Tendon slack differs a little from grasp to grasp (cable creep, knot seating): the
        # servo position at which each tendon is taut is redrawn, so angles → pose changes too.
        self._q_offset = np.asarray(cfg.q_offset) + self.rng.normal(0.0, cfg.tendon_offset_std, 2)
        self._setpoint = self._q_offset.copy()
        self._set_ctrl()
        mujoco.mj_forward(m, d)
        self._load_state = np.zeros(2)
        self.sensor.zero(self.pad_deflection_rad())
        closed = np.zeros(2, dtype=bool)
        # The two servos never close at quite the same speed: the first finger to touch pushes
        # the object off-centre before the other arrives (the published first x has 2.6 mm std).
        speed = np.clip(1.0 + self.rng.normal(0.0, cfg.grasp_speed_spread, 2), 0.3, 2.0)
        try:
            for _ in range(cfg.grasp_max_steps):
                # Each finger closes until its own load reaches the closing load.
                # Fast until the fingers meet resistance, then slowly up to the closing load.
                load = self.tension_n() * cfg.load_units_per_newton
                rate = np.where(load < cfg.grasp_slow_below * cfg.closing_load_units,
                                cfg.grasp_rate_fast, cfg.grasp_rate) * speed
                self._setpoint = self._setpoint + np.where(closed, 0.0, rate)
                self._set_ctrl()
                self._step(self._substeps)
                reached = self.tension_n() * cfg.load_units_per_newton >= cfg.closing_load_units
                # A finger that reached the closing load holds where its servo is now (the rig
                # stops raising the set-point; the servo settles where it stands).
                newly = reached & ~closed
                if newly.any():
                    # Hold the present tension: set-point = position + tension / servo stiffness.
                    kp = self.model.actuator_gainprm[:2, 0]
                    hold = servo_position(self.data.qpos[self._spool_qadr] + self.tension_n() / kp,
                                          self._q_offset, cfg.tendon_m_per_unit)
                    self._setpoint = np.where(newly, hold, self._setpoint)
                    self._set_ctrl()
                closed |= reached
                if closed.all():
                    break
        finally:
            m.opt.gravity[:] = self._gravity
            m.dof_damping[self._obj_dadr] = self._obj_damping
        if not closed.all():
            return False
        for _ in range(cfg.settle_steps):
            self._step(self._substeps)
        return bool(self.finger_contacts().all() and self._in_workspace())

    def _in_workspace(self) -> bool:
        x, y, _ = self.object_pose_world()
        cfg = self.config
        return cfg.workspace_x_mm[0] <= x <= cfg.workspace_x_mm[1] and \
            cfg.workspace_y_mm[0] <= y <= cfg.workspace_y_mm[1]

    def read(self) -> HapticSample:
        """The latest sample (after `grasp` or the last `apply`, including the final one)."""
        if self._sample is None:
            raise SimulationError("SimHand.read() before grasp()")
        return self._sample

    def apply(self, action: np.ndarray) -> HapticSample:
        """Move the set-points by ``setpoint_per_action × action`` and simulate one control step.

        Raises:
            EpisodeEnded: ``load`` when a |load| reaches ``overload_units`` (the tendons are then
                released); ``drop`` when the object left the workspace or was touched by fewer
                than both fingers for ``drop_contact_lost_s`` (checked every
                ``drop_check_period_s``; the step then ends early, at the moment of the
                detection, as the rig's logging stopped when the object fell). `read` returns the
                final sample.
        """
        if self._ended is not None:
            raise EpisodeEnded(self._ended, f"episode already ended ({self._ended})")
        a = self.clip_action(action)
        cfg = self.config
        self._setpoint = self._setpoint + cfg.setpoint_per_action * a
        self._set_ctrl()
        dropped = False
        done = 0
        dt = self.model.opt.timestep
        while done < self._substeps:
            n = min(self._check_substeps, self._substeps - done)
            self._step(n, check=False)
            done += n
            self._lost_s = 0.0 if self._both_fingers_touch() else self._lost_s + n * dt
            if self._lost_s >= cfg.drop_contact_lost_s - 1e-9 or not self._in_workspace():
                dropped = True
                break
        self._check_warnings()
        self._steps += 1
        self._substeps_done += done
        self._time = self._substeps_done * dt
        self._sample = self._measure()
        if np.abs(self._sample.load).max() >= cfg.overload_units:
            self._ended = "load"
        elif dropped:
            self._ended = "drop"
        if self._ended is not None:
            self._open()
            raise EpisodeEnded(self._ended)
        return self._sample

    def _open(self) -> None:
        # The rig's overload stop: release both tendons (no further simulation needed).
        self._setpoint = self._q_offset - 0.1
        self._set_ctrl()

    def release(self) -> None:
        """Open the fingers and end the episode (``ok`` unless it already ended)."""
        if self._ended is None:
            self._ended = "ok"
        self._open()

    def true_pose(self) -> np.ndarray | None:
        """(3,) ``[x_mm, y_mm, theta_rad]`` in the published data's convention.

        x lateral, y along the fingers (the MuJoCo frame, in mm); θ turns the other way than
        MuJoCo's right-handed angle about z, as in the published data, whose recording code
        swapped the tracker's x and y but kept its angle (there, rolling toward +x turns θ
        negative: −0.12°/step for action (0.01, −0.01) on cyl30). θ is relative to the episode's
        first row for the cylinders (as in the published data), absolute otherwise; wrapped to
        [-π, π).
        """
        p = self.object_pose_world()
        p[2] = (-(p[2] - self._theta_ref) + np.pi) % (2.0 * np.pi) - np.pi
        return p

    @property
    def end_reason(self) -> str | None:  # noqa: D102
        return self._ended

    @property
    def setpoint(self) -> np.ndarray:
        """(2,) current servo set-points, normalised."""
        return self._setpoint.copy()

    @property
    def step_index(self) -> int:
        """Control steps since the grasp."""
        return self._steps

    def warning_counts(self) -> dict[str, int]:
        """MuJoCo warning counters (all zero in a healthy run)."""
        return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(self.data.warning)}

    def close(self) -> None:
        """Nothing to free beyond Python objects; safe to call twice."""
        self._ended = self._ended or "ok"
