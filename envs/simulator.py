"""The ultrasound simulator core: MuJoCo arm dynamics, analytic tissue, control stack, imaging.

One ``UltrasoundSim`` owns the compiled scene (``envs/entities/arena.py``) and steps it frame by frame:
each frame runs ``substeps`` physics steps of the arm under hybrid force/motion control with the
tissue's force applied to the probe, then forms one B-mode image. The TorchRL, Gymnasium and
dm_control environments are thin layers over this class.

Examples:
    >>> sim = UltrasoundSim(imaging=False)
    >>> frame = sim.reset(location="thoracic_2", force=2.0)
    >>> frame = sim.step(2.0)
    >>> 1.0 < frame.contact_force < 3.0
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np
from dm_control import mjcf

from capo_rl.envs.entities.arena import PHANTOM_ORIGIN, build_scene
from capo_rl.envs.entities.ft_sensor import FTReadingModel
from capo_rl.envs.entities.probe import PROBE_MASS_KG
from capo_rl.envs.imaging.bmode import BModeImage, BModeSimulator
from capo_rl.envs.imaging.formation import equilibrium_lens_pose, form_image
from capo_rl.envs.physics import contact
from capo_rl.envs.physics.control import (
    ForceShield,
    MotionGains,
    PathPlanner,
    PIForceController,
    orientation_target,
    rotation_error,
    task_space_inertia,
)
from capo_rl.envs.physics.control_cycle import (
    CycleParams,
    CycleState,
    FrameTargets,
    MujocoViews,
    control_cycle,
    tissue_wrench,
)
from capo_rl.envs.physics.phantom import KEY_LOCATIONS, Phantom
from capo_rl.envs.physics.steering import ProcessTracker
from capo_rl.envs.physics.tissue import DEFAULT_MEAN_STIFFNESS, TissueMechanics, calibrate_for_phantom

FRAME_PERIOD_S = 0.04
"""One image every 40 ms: 25 frames/s, a B-mode frame rate of a USB linear probe."""
IK_TOLERANCE_M = 1e-6
RESET_POSE_CACHE = 64
"""Reset poses a simulator remembers (:meth:`UltrasoundSim._lens_pose`): two per key location and initial force."""


_CALIBRATIONS: dict[tuple, float] = {}
"""``calibrate_for_phantom`` results of this process, by phantom geometry (its frozen ``PhantomConfig``) and stiffness."""


def _calibrated(phantom: Phantom, mean_stiffness: float) -> float:
    """``calibrate_for_phantom(phantom, mean_stiffness)``, once per phantom geometry and stiffness: a pure function
    of the two (200 bisection steps, 0.17 s: measured 2026-12-24 on this 2-core machine under load), and a sweep
    worker builds a simulator per run and scan on the same few phantoms."""
    key = (phantom.config, float(mean_stiffness))
    if key not in _CALIBRATIONS:
        _CALIBRATIONS[key] = calibrate_for_phantom(phantom, mean_stiffness)
    return _CALIBRATIONS[key]


@dataclass
class Frame:
    """What one frame of the simulator observed (phantom-frame poses, SI units)."""

    image: np.ndarray | None
    """(H, W) float32 display image in [0, 1] (None when imaging is off)."""
    bmode: BModeImage | None
    force: np.ndarray
    """Measured force (N) the probe applies to the tissue, probe frame (z = beam), from the F/T sensor."""
    contact_force: float
    """True elastic contact force (N): the simulator's ground truth, not observable on a robot."""
    max_measured_force: float
    """Largest measured force magnitude over the frame's physics steps."""
    indentation: float
    """Lens depth below the undeformed skin at first contact (m)."""
    probe_position: np.ndarray
    """Lens centre, phantom frame (m)."""
    probe_quaternion: np.ndarray
    """Lens orientation (w, x, y, z), phantom frame = world orientation."""
    setpoint: float
    """Force set-point the shield passed (N)."""
    shield_clamped: bool
    """Whether the shield changed the requested set-point this frame."""
    shield_tripped: bool
    """Whether the measured force passed the hard limit (the episode must stop)."""
    axis_error_deg: float
    """Angle between the beam and the skin's inward normal under the lens."""
    tracking_error: float
    """Lateral miss (m, phantom x) of the beam axis at the true spinous-process tip's depth: the simulator's
    ground truth of how well the planner keeps the process centred."""
    location: float
    """Caudo-cranial position of the lens (m from the sacrum)."""
    time: float


@dataclass
class UltrasoundSim:
    """Arm + F/T sensor + probe + phantom, stepped one image frame at a time.

    Args:
        phantom: the phantom (``Phantom(phantom_seed=...)``); default the nominal one.
        mean_stiffness: mean stiffness (N/m) over the six key locations (paper: 195).
        half_coupling_pressure: contact pressure (Pa) at which the round-trip coupling is 0.5
            (``contact.HALF_COUPLING_PRESSURE_PA``); with ``mean_stiffness``, the world's two calibrated
            constants (the sensitivity benchmarks vary both).
        image_shape: (H, W) of the B-mode image.
        frame_period: seconds of physics per frame (a multiple of the physics timestep, 4 ms in ``assets/arena.xml``).
        imaging: False skips image formation (physics-only benchmarks).
        seed: seeds sensor noise and electronic image noise.
        steer_on_detections: while scanning, steer on a :class:`ProcessTracker` (``self.tracker``) that the
            caller feeds with the detector's located points (``envs/task.py``), as the paper's planner
            does; False steers on the ground-truth tip (the ``planner="truth"`` ablation). Holding a key
            location, the probe stays where the operator placed it (on the process) either way.
    """

    phantom: Phantom = field(default_factory=Phantom)
    mean_stiffness: float = DEFAULT_MEAN_STIFFNESS
    image_shape: tuple[int, int] = (128, 128)
    frame_period: float = FRAME_PERIOD_S
    imaging: bool = True
    seed: int = 0
    shield: ForceShield = field(default_factory=ForceShield)
    gains: MotionGains = field(default_factory=MotionGains)
    steer_on_detections: bool = False
    half_coupling_pressure: float = contact.HALF_COUPLING_PRESSURE_PA

    def __post_init__(self):
        if not (math.isfinite(self.half_coupling_pressure) and self.half_coupling_pressure > 0):
            raise ValueError(f"half_coupling_pressure={self.half_coupling_pressure!r} must be a positive finite pressure (Pa)")
        self.arena, self.scene = build_scene(self.phantom)
        self.bind(mjcf.Physics.from_mjcf_model(self.arena.mjcf_model))
        substeps = self.frame_period / self.dt
        if not (self.frame_period > 0 and abs(substeps - round(substeps)) < 1e-6):
            raise ValueError(f"frame_period={self.frame_period} s must be a positive multiple of the {self.dt} s timestep")
        self.substeps = int(round(substeps))
        self.deep_stiffness = _calibrated(self.phantom, self.mean_stiffness)
        self._minv_jt_t = np.zeros((6, self.model.nv))
        self._q_seed = np.array([0.0, 0.3, -1.0, 0.0, 0.7, 0.0])
        self.rng = np.random.default_rng(self.seed)
        self.reading = FTReadingModel(PROBE_MASS_KG, self.rng, payload_com=(0.0, 0.0, -self._probe_com_offset()))
        self.pi = PIForceController()
        self.bmode = None
        if self.imaging:
            self.bmode = BModeSimulator(self.phantom, image_shape=self.image_shape)
        self.planner = PathPlanner(y=0.0)
        self.tracker: ProcessTracker | None = None
        self._exact_contact: tuple[bytes, np.ndarray, np.ndarray] | None = None  # (pose, penetration, normal): _footprint
        self._noise = np.zeros((0, 6))  # the frame's F/T noise, one row per control cycle (drawn in begin_frame)
        self._noise_row = 0
        self._planned_tip: tuple[float, tuple[float, float]] | None = None  # (y, the true tip's (x, z) there)
        self._reset_poses: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # _lens_pose's

    # ----- set-up -----------------------------------------------------------------------------
    def bind(self, physics: mjcf.Physics) -> None:
        """Run on ``physics`` (a compiled copy of ``self.arena``, e.g. the one a composer env made)."""
        self.physics = physics
        self.model, self.data = physics.model.ptr, physics.data.ptr
        self.dt = float(self.model.opt.timestep)

        def index(kind, element):
            return int(mujoco.mj_name2id(self.model, kind, element.full_identifier))

        self._face = index(mujoco.mjtObj.mjOBJ_SITE, self.scene.probe.face)
        self._probe_body = index(mujoco.mjtObj.mjOBJ_BODY, self.scene.probe.body)
        sensors = self.scene.sensor
        self._force_adr = int(self.model.sensor_adr[index(mujoco.mjtObj.mjOBJ_SENSOR, sensors.force_sensor)])
        self._torque_adr = int(self.model.sensor_adr[index(mujoco.mjtObj.mjOBJ_SENSOR, sensors.torque_sensor)])
        d = self.data
        self._jac = np.zeros((6, self.model.nv))
        self._mj = MujocoViews(
            site_pos=d.site_xpos[self._face], site_mat=d.site_xmat[self._face].reshape(3, 3),
            probe_com=d.xipos[self._probe_body], probe_mat=d.xmat[self._probe_body].reshape(3, 3), jac=self._jac,
            qvel=d.qvel, qfrc_bias=d.qfrc_bias, sensor_force=d.sensordata[self._force_adr:self._force_adr + 3],
            sensor_torque=d.sensordata[self._torque_adr:self._torque_adr + 3], ctrl=d.ctrl,
            probe_wrench=d.xfrc_applied[self._probe_body])

    def _probe_com_offset(self) -> float:
        """Distance from the mount site to the probe's centre of mass, along the beam (m)."""
        mujoco.mj_forward(self.model, self.data)
        com = self.data.xipos[self._probe_body]
        mount = self.data.xpos[self._probe_body]
        beam = self.data.xmat[self._probe_body].reshape(3, 3)[:, 2]
        return -float(np.dot(com - mount, beam))

    def mechanics_at(self, y: float) -> TissueMechanics:
        """The tissue's force-indentation law at caudo-cranial position ``y``."""
        return TissueMechanics(float(self.phantom.tissue_thickness(y)), self.deep_stiffness)

    def _solve_ik(self, position: np.ndarray, R: np.ndarray) -> None:
        """Damped least-squares IK of the lens site to a world pose (from the last solution).

        Not dm_control's ``inverse_kinematics.qpos_from_site_pose``: from the same seeds and to the same
        ``IK_TOLERANCE_M`` it stops elsewhere within the tolerance, up to 1.8e-6 rad from these solutions
        over the six key locations and five scan positions (this loop stops at residuals of up to 6e-7),
        more than the 1e-6 rad that a swap may move the reset poses.
        """
        m, d = self.model, self.data
        d.qpos[:] = self._q_seed
        for _ in range(200):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err = np.concatenate([position - d.site_xpos[self._face],
                                  rotation_error(d.site_xmat[self._face].reshape(3, 3), R)])
            if np.linalg.norm(err) < IK_TOLERANCE_M:
                break
            mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self._face)
            J = self._jac
            d.qpos[:] += J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
        else:
            raise RuntimeError(f"IK did not reach the lens pose {position.round(4).tolist()} "
                               f"(residual {np.linalg.norm(err):.2e})")
        self._q_seed = d.qpos.copy()

    def reset(self, location: str | None = None, y: float | None = None, force: float = 0.5,
              speed: float = 0.0, y_end: float = math.inf, seed: int | None = None) -> Frame:
        """Put the probe in equilibrium at ``force`` on a key ``location`` (or at ``y`` along the spine).

        ``speed`` > 0 scans cranially (paper: 0.003 m/s) until ``y_end``.
        """
        if (location is None) == (y is None):
            raise ValueError(f"give exactly one of location (one of {sorted(KEY_LOCATIONS)}) or y, got {location!r}, {y!r}")
        if location is not None:
            y = self.phantom.key_location(location)[1]
        if not (-0.01 <= y <= self.phantom.length + 0.01):
            raise ValueError(f"y={y} m must lie on the scanned spine, [0, {self.phantom.length:.3f}] m")
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.reading.rng = self.rng
        force, _ = self.shield.sanitize(force)
        self.planner = PathPlanner(y=float(y), speed=speed, y_end=y_end)
        x = float(self.phantom.centreline(y))
        self._mechanics = self.mechanics_at(y)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        # tare in air: lens 10 mm above the skin, at rest, gravity compensated
        centre, R = self._lens_pose(x, y, -0.01)
        self._solve_ik(centre + PHANTOM_ORIGIN, R)
        self._rest_forward()
        self.reading.tare(self._raw_force(), self._raw_torque(), self._probe_rotation())
        # then in contact: the indentation that balances ``force``, the beam through the process
        depth = float(self._mechanics.indentation(force))
        self.pi.reset(measured=force)
        self.tracker = None
        self._target_position = self._process_target(y)
        if self.steer_on_detections and speed > 0:  # the operator starts the scan on the process
            self.tracker = ProcessTracker(x=float(self._target_position[0]), y=float(y), z=float(self._target_position[2]))
        centre, R = self._lens_pose(x, y, depth, through=self._target_position)
        self._solve_ik(centre + PHANTOM_ORIGIN, R)
        self._rest_forward()
        self._target_R = R
        self.shield.reset(force)
        self._setpoint = force
        self._position_integral = np.zeros(3)
        self._refresh_frame_targets()
        force_offset, torque_offset = self.reading.offsets
        self._params = CycleParams(
            origin=PHANTOM_ORIGIN, force_offset=force_offset, torque_offset=torque_offset,
            payload_com=self.reading.payload_com,
            reading=np.array([self.reading.payload_mass, self.reading.noise_force, self.reading.noise_torque]),
            shield=np.array([self.shield.hard_limit, self.shield.slew_rate]), pi=self.pi.params,
            gains=self.gains.vector, integral_limit=float(self.gains.position_integral_limit))
        self._state = CycleState(shield=self.shield.state, pi=self.pi.state, position_integral=self._position_integral,
                                 force=np.zeros(3))
        self._noise, self._noise_row = np.zeros((0, 6)), 0
        self.time = 0.0
        self._frame_count = 0
        self._max_force, self._clamped, self._tripped = 0.0, False, False
        self._last_force = None
        return self._observe(max_force=0.0, clamped=False, tripped=False)

    def _lens_pose(self, x: float, y: float, depth: float, through: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``formation.equilibrium_lens_pose`` on this sim's phantom, remembered per argument: a pure function of
        them, and a key-location episode resets to the same two poses every time (3-5 ms of its 11-16 ms reset:
        measured 2026-12-24 on this 2-core machine under load, lumbar_2, cProfile of 100 resets)."""
        key = (float(x), float(y), float(depth), None if through is None else np.asarray(through, dtype=float).tobytes())
        pose = self._reset_poses.get(key)
        if pose is None:
            if len(self._reset_poses) >= RESET_POSE_CACHE:  # scans reset anywhere along the back: keep it bounded
                self._reset_poses.clear()
            pose = self._reset_poses[key] = equilibrium_lens_pose(self.phantom, x, y, depth, through=through)
        return pose[0].copy(), pose[1].copy()

    def _rest_forward(self) -> None:
        """Zero velocity, gravity-compensating torques, and a forward pass (sensors at static load).

        The compensation stays in ``qfrc_applied`` until :meth:`begin_frame` clears it, so a second
        forward pass at this state (dm_control's ``reset_context`` runs one when a composer reset
        ends) reproduces the same static readings instead of an arm falling under gravity.
        """
        m, d = self.model, self.data
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        self._sample_skin()
        self._update_task_inertia()
        d.qfrc_applied[:] = d.qfrc_bias
        self._apply_tissue_force()
        mujoco.mj_forward(m, d)

    # ----- the physics step ---------------------------------------------------------------------
    def _raw_force(self) -> np.ndarray:
        return self._mj.sensor_force.copy()

    def _raw_torque(self) -> np.ndarray:
        return self._mj.sensor_torque.copy()

    def _probe_rotation(self) -> np.ndarray:
        return self._mj.probe_mat

    def _footprint(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The lens's phantom position and rotation, and a fresh skin evaluation under it: the footprint's
        penetration and the fitted plane's normal (``contact.footprint_plane``). A frame's observation, the
        next frame's targets and its skin patch all see the same pose, so it is evaluated once per pose."""
        centre = self._mj.site_pos - PHANTOM_ORIGIN
        R = self._mj.site_mat.copy()
        key = centre.tobytes() + R.tobytes()
        if self._exact_contact is None or self._exact_contact[0] != key:
            self._exact_contact = (key, *contact.footprint_plane(self.phantom, centre, R))
        _, penetration, normal = self._exact_contact
        return centre, R, penetration, normal

    def _contact_state(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """Indentation, the lens's phantom position, its rotation, and the skin plane's normal under it, from a
        fresh skin evaluation (the physics steps use the frame's ``SkinPatch`` instead)."""
        centre, R, penetration, normal = self._footprint()
        return float(penetration.max()), centre, R, normal.copy()

    def _update_task_inertia(self) -> None:
        """The operational-space inertia at the current configuration (refreshed once per frame)."""
        m, d = self.model, self.data
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self._face)
        mujoco.mj_solveM(m, d, self._minv_jt_t, self._jac)
        self._task_inertia = task_space_inertia(self._jac, self._minv_jt_t.T)

    def _sample_skin(self) -> None:
        """Sample the skin under the lens for this frame's physics steps (``contact.SkinPatch``)."""
        centre, R, penetration, normal = self._footprint()
        self._patch = contact.SkinPatch(self.phantom, centre, R, plane=(penetration.copy(), normal.copy()))

    def _apply_tissue_force(self) -> None:
        """Set the tissue's force on the probe (xfrc_applied) from the current state."""
        mujoco.mj_jacSite(self.model, self.data, self._jac[:3], self._jac[3:], self._face)
        tissue_wrench(self._mj, self._patch.arrays, self._mechanics.law_params, PHANTOM_ORIGIN)

    def control(self) -> None:
        """One control cycle at the current state (after ``mj_step1``): tissue force, sensor, shield,
        force and motion control; sets ``ctrl``. dm_control's ``Physics.step`` leaves the state in
        this condition too, so a composer task calls this from ``before_substep``. The cycle itself is
        compiled (``envs/physics/control_cycle.py``); it reads the gains, the shield's limits and the
        sensor's tare as :meth:`reset` left them, so a change to them takes effect at the next reset."""
        mujoco.mj_jacSite(self.model, self.data, self._jac[:3], self._jac[3:], self._face)
        if self._noise_row >= len(self._noise):  # a cycle beyond the frame's substeps (or none drawn yet)
            self._noise, self._noise_row = self.reading.draw_noise(self.substeps), 0
        noise = self._noise[self._noise_row]
        self._noise_row += 1
        measured, self._tripped = control_cycle(self._mj, self._frame_targets, self._params, self._state, noise,
                                                self._setpoint, self.dt, self._tripped)
        self._last_force = self._state.force
        self._max_force = max(self._max_force, measured)
        self.time += self.dt

    def _update_targets(self) -> None:
        """Path planner and orientation regulator, at the frame rate: the process centred, lens normal
        to the skin under it (the paper's 'closest point on the phantom surface')."""
        y = self.planner.advance(self.frame_period)
        _, lens, _, normal = self._contact_state()
        self._sample_skin()
        self._update_task_inertia()
        self._mechanics = self.mechanics_at(lens[1])  # the tissue law changes little within a frame
        self._target_R = orientation_target(normal)
        self._target_position = self._process_target(y)
        self._refresh_frame_targets()

    def _refresh_frame_targets(self) -> None:
        """What the frame's control cycles read: the skin patch, the tissue law, the task inertia, the targets."""
        self._frame_targets = FrameTargets(patch=self._patch.arrays, law=self._mechanics.law_params,
                                           task_inertia=self._task_inertia, target_position=self._target_position,
                                           target_rotation=np.ascontiguousarray(self._target_R))

    def _process_target(self, y: float) -> np.ndarray:
        """Where the beam is steered at ``y``: the tracker's estimate of the process tip while it steers, else
        the true tip sunk with the torso; either way the process stays centred in the image whatever the
        lens's tilt and depth."""
        if self.tracker is not None:
            x, z = self.tracker.target(y)
            return np.array([x, y, z])
        if self._planned_tip is None or self._planned_tip[0] != y:  # holding a key location, y stays put
            self._planned_tip = (y, tuple(float(v) for v in self.phantom.spinous_process_tip(y)))
        x, z = self._planned_tip[1]
        return np.array([x, y, z - max(self.pi.filtered, 0.0) / self.deep_stiffness])

    def begin_frame(self, setpoint: float) -> None:
        """Take the frame's set-point (the shield sanitizes it) and update the path and orientation targets."""
        self._setpoint, self._clamped = self.shield.sanitize(setpoint)
        self._max_force = 0.0  # a trip latches until the next reset
        self.data.qfrc_applied[:] = 0.0  # the reset's gravity compensation (see _rest_forward): the controller takes over
        self._update_targets()
        # the F/T noise of the frame's cycles, drawn at once: the same stream as one draw per cycle
        self._noise, self._noise_row = self.reading.draw_noise(self.substeps), 0

    def end_frame(self) -> Frame:
        """Observe at the end of a frame (image included)."""
        self._frame_count += 1
        return self._observe(self._max_force, self._clamped, self._tripped)

    def step(self, setpoint: float) -> Frame:
        """Run one frame with force ``setpoint`` (N) and observe. After a shield trip the force
        command stays withdrawn (the tissue pushes the probe off) until the next reset."""
        self.begin_frame(setpoint)
        for _ in range(self.substeps):
            self.control()
            self.physics.step()  # dm_control's step: mj_step2, then mj_step1 (the state control() expects)
        return self.end_frame()

    # ----- observation --------------------------------------------------------------------------
    def _observe(self, max_force: float, clamped: bool, tripped: bool) -> Frame:
        d = self.data
        delta, centre, R, normal = self._contact_state()
        elastic = float(self._mechanics.force(delta)) if delta > 0 else 0.0
        if self._last_force is None:  # at reset: a fresh reading; else the frame's last control cycle's
            self._last_force, _ = self.reading.read(self._raw_force(), self._raw_torque(), self._probe_rotation())
        force = self._last_force.copy()
        self._max_force = max(self._max_force, float(np.linalg.norm(force)))
        max_force = self._max_force
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.site_xmat[self._face])
        image = bmode = None
        if self.bmode is not None:
            bmode = form_image(self.bmode, centre, R, elastic, self.deep_stiffness, self.rng, self.half_coupling_pressure)
            image = bmode.image
        axis_error = math.degrees(math.acos(min(1.0, max(-1.0, float(-R[:, 2] @ normal)))))
        tip_x, tip_z = (float(v) for v in self.phantom.spinous_process_tip(centre[1]))
        beam = R[:, 2]
        sunk_z = tip_z - max(elastic, 0.0) / self.deep_stiffness
        miss = centre[0] + beam[0] * (sunk_z - centre[2]) / beam[2] - tip_x if abs(beam[2]) > 1e-6 else math.inf
        return Frame(image=image, bmode=bmode, force=force, contact_force=elastic, max_measured_force=max_force,
                     indentation=max(delta, 0.0), probe_position=centre.copy(), probe_quaternion=quat,
                     setpoint=self.shield.current, shield_clamped=clamped, shield_tripped=tripped,
                     axis_error_deg=axis_error, tracking_error=float(miss), location=float(centre[1]), time=self.time)
