"""The six-axis force/torque sensor between flange and probe, and how its reading becomes a force.

MuJoCo's ``force``/``torque`` sensors on the probe's mount site report what the sensor transmits
to the probe: the contact force, plus the probe's weight and inertia. A real F/T pipeline (the
xArm's and Robotiq's both do this) tares the sensor and compensates the payload's gravity for the
current orientation; this module does the same, then adds the datasheet's noise, which MuJoCo's
``noise`` attribute does not.

Sign convention of the result: the force the *probe applies to the tissue*, in the probe frame
(z = beam axis), so pressing gives a positive ``force[2]``.

Examples:
    >>> sensor = FTSensor()
    >>> sensor.tool.name
    'tool'
    >>> model = FTReadingModel(payload_mass=0.12, rng=np.random.default_rng(0), noise_force=0.0, noise_torque=0.0)
    >>> R = np.eye(3)  # probe frame = world frame, beam pointing up (+z)
    >>> raw = np.array([0.0, 0.0, 0.12 * 9.81])  # what MuJoCo reads of the hanging probe
    >>> model.tare(raw, np.zeros(3), R)
    >>> (model.read(raw + [0.0, 0.0, 2.0], np.zeros(3), R)[0].round(6) + 0.0).tolist()  # the tissue pushes back 2 N
    [0.0, 0.0, 2.0]
"""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable

from capo_rl.envs.entities.base import Element, FileEntity
from capo_rl.envs.physics.control import cross3

ASSET = Path(__file__).parent / "assets" / "ft_sensor.xml"

FORCE_NOISE_N = 0.1
"""Signal noise of the Robotiq FT 300 on Fx, Fy, Fz (datasheet: 0.1 N), the paper's sensor (Sec. VI-A)."""
TORQUE_NOISE_NM = 0.005
"""Signal noise of the Robotiq FT 300 on Mx, My, Mz (datasheet: 0.005 N m)."""
GRAVITY_M_PER_S2 = 9.81


class FTSensorObservables(composer.Observables):
    """The raw (untared, noise-free) MuJoCo force and torque readings; ``FTReadingModel`` makes them a measurement."""

    # the sensors exist only after attach_tool, so they are bound when read, not when built
    @composer.observable
    def raw_force(self):
        return observable.Generic(lambda physics: physics.bind(self._entity.force_sensor).sensordata.copy())

    @composer.observable
    def raw_torque(self):
        return observable.Generic(lambda physics: physics.bind(self._entity.torque_sensor).sensordata.copy())


class FTSensor(FileEntity):
    """Sensor housing with a ``tool`` site; ``attach_tool`` mounts a probe and adds the MuJoCo sensors."""

    ASSET = ASSET
    OBSERVABLES = FTSensorObservables
    tool = Element("site", "tool", "Tool-side mounting face of the sensor.")

    def _build(self, name: str | None = None) -> None:
        super()._build(name)
        self._force = self._torque = None

    def attach_tool(self, tool: composer.Entity, mount_site) -> None:
        """Attach ``tool`` at the sensor's tool face and measure at ``mount_site`` (a site of the tool's body)."""
        self.attach(tool, attach_site=self.tool)
        self._force = self._mjcf_root.sensor.add("force", name="ft_force", site=mount_site)
        self._torque = self._mjcf_root.sensor.add("torque", name="ft_torque", site=mount_site)

    @property
    def force_sensor(self):
        """The MuJoCo force sensor element (``None`` before ``attach_tool``)."""
        return self._force

    @property
    def torque_sensor(self):
        """The MuJoCo torque sensor element (``None`` before ``attach_tool``)."""
        return self._torque


class FTReadingModel:
    """Tare, payload-gravity compensation and noise: raw MuJoCo reading -> force on the tissue.

    Args:
        payload_mass: mass below the sensor (kg), whose weight is compensated.
        payload_com: its centre of mass in the sensor frame (m).
        rng: the noise's generator (seeded by the env).
        noise_force / noise_torque: standard deviations per axis (datasheet values by default).
    """

    def __init__(self, payload_mass: float, rng: np.random.Generator, payload_com=(0.0, 0.0, 0.0),
                 noise_force: float = FORCE_NOISE_N, noise_torque: float = TORQUE_NOISE_NM):
        self.payload_mass = float(payload_mass)
        self.payload_com = np.asarray(payload_com, dtype=float)
        self.rng = rng
        self.noise_force, self.noise_torque = float(noise_force), float(noise_torque)
        self._force_offset = np.zeros(3)
        self._torque_offset = np.zeros(3)

    def tare(self, raw_force, raw_torque, R: np.ndarray) -> None:
        """Zero the sensor with no contact: remember the offset beyond the payload's gravity."""
        gravity_force, gravity_torque = payload_load(R, self.payload_mass, self.payload_com)
        self._force_offset = np.asarray(raw_force, dtype=float) - gravity_force
        self._torque_offset = np.asarray(raw_torque, dtype=float) - gravity_torque

    @property
    def offsets(self) -> tuple[np.ndarray, np.ndarray]:
        """The tare's force and torque offsets (what ``compensated_reading`` takes)."""
        return self._force_offset, self._torque_offset

    def draw_noise(self, n: int) -> np.ndarray:
        """Standard-normal noise for ``n`` readings, ``(n, 6)``: force axes, then torque axes (zeros when noise
        is off). Drawn ``n`` at a time, the stream is the same as ``n`` draws of one."""
        if self.noise_force or self.noise_torque:
            return self.rng.standard_normal((n, 6))
        return np.zeros((n, 6))

    def read(self, raw_force, raw_torque, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Force and torque the probe applies to the tissue (probe frame), with sensor noise."""
        force, torque = np.empty(3), np.empty(3)
        compensated_reading(np.asarray(raw_force, dtype=float), np.asarray(raw_torque, dtype=float), np.asarray(R),
                            self._force_offset, self._torque_offset, self.payload_mass, self.payload_com,
                            self.draw_noise(1)[0], self.noise_force, self.noise_torque, force, torque)
        return force, torque


@numba.njit(cache=True, nogil=True)
def payload_load(R, payload_mass, payload_com):
    """What the sensor reads of a static payload when the sensor frame has world rotation ``R``: (force, torque).

    >>> f, t = payload_load(np.eye(3), 0.1, np.zeros(3))  # beam up: the sensor holds 0.981 N up
    >>> f.round(6).tolist(), (t + 0.0).tolist()
    ([0.0, 0.0, 0.981], [0.0, 0.0, 0.0])
    """
    # the payload's weight in the sensor frame, R^T (0, 0, -g m); the sensor holds it up: minus it (and its moment)
    weight_z = -GRAVITY_M_PER_S2 * payload_mass
    weight_sensor = np.empty(3)
    for i in range(3):
        weight_sensor[i] = R[2, i] * weight_z
    return -weight_sensor, -cross3(payload_com, weight_sensor)


@numba.njit(cache=True, nogil=True)
def compensated_reading(raw_force, raw_torque, R, force_offset, torque_offset, payload_mass, payload_com, noise,
                        noise_force, noise_torque, force_out, torque_out):
    """``FTReadingModel.read`` from its arrays, into ``force_out`` and ``torque_out``; ``noise``: 6 standard normals."""
    gravity_force, gravity_torque = payload_load(R, payload_mass, payload_com)
    for i in range(3):
        force_out[i] = raw_force[i] - force_offset[i] - gravity_force[i] + noise_force * noise[i]
        torque_out[i] = raw_torque[i] - torque_offset[i] - gravity_torque[i] + noise_torque * noise[3 + i]
