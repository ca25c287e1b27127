"""The coupled vehicle + guideway + controller system in one state vector.

This wires the three unit modules together (it adds no equation of its own) for the
monolithic reference engine. State vector layout (``StateLayout``)::

    [ vehicle (28): q(10), qdot(10), di(8) | controller (40): 8 x 5 | girder q | girder qdot ]

For one span with 5 modes that is 78 states, as in the paper (Sec. 2.6).

Evaluation order inside one right-hand side (there is no algebraic loop):
guideway surface -> vehicle forces and accelerations -> controller voltage
(direct feedthrough of the measured acceleration) -> current rates and modal loads.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fmus.controller import maglev_controller_model as ctl
from fmus.guideway import maglev_guideway_model as gw
from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.scenario import Scenario


class StateLayout(NamedTuple):
    vehicle: slice
    controller: slice
    girder_q: slice
    girder_qd: slice
    size: int


class Sample(NamedTuple):
    """Responses of the coupled system at one instant (SI units)."""

    airgap: np.ndarray  # (16,) magnet gap deviation [m]
    force: np.ndarray  # (16,) magnet force [N]
    sensor_gap: np.ndarray  # (8,) [m]
    sensor_acc: np.ndarray  # (8,) [m/s^2]
    carbody_acc: float  # [m/s^2, down +]
    carbody_pitch_acc: float  # [rad/s^2]
    bogie_acc: np.ndarray  # (4,) [m/s^2]
    current: np.ndarray  # (8,) current deviation [A]
    voltage: np.ndarray  # (8,) voltage deviation [V]
    deflection_mid: float  # midspan deflection of the monitored span [m]
    moment_mid: float  # midspan bending moment of the monitored span [N m]


class CoupledSystem:
    """Right-hand side of the whole system for the monolithic engine."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.vehicle = scenario.vehicle_params()
        self.guideway = scenario.guideway_params()
        self.controller = ctl.utm01_matrices(scenario.controller_params())
        self.irregularity = scenario.irregularity()
        self.speed_m_s = scenario.speed_m_s
        self.start_x_m = scenario.start_x_m
        m = self.vehicle.matrices
        self._offsets = np.concatenate((m.magnet_x_m, m.sensor_x_m))  # 16 magnets then 8 sensors
        n_g = int(np.prod(self.guideway.state_shape))
        nv, nc = veh.STATE_SIZE, ctl.STATE_SIZE
        self.layout = StateLayout(
            vehicle=slice(0, nv),
            controller=slice(nv, nv + nc),
            girder_q=slice(nv + nc, nv + nc + n_g),
            girder_qd=slice(nv + nc + n_g, nv + nc + 2 * n_g),
            size=nv + nc + 2 * n_g,
        )

    def initial_state(self) -> np.ndarray:
        """Static equilibrium on the rigid approach: every deviation is zero."""
        return np.zeros(self.layout.size)

    def car_position(self, t: float) -> float:
        return self.start_x_m + self.speed_m_s * t

    def evaluate(self, t: float, y: np.ndarray) -> tuple[np.ndarray, veh.VehicleResponse, np.ndarray, np.ndarray]:
        """``(dy/dt, vehicle response, voltages, girder q)`` at time ``t`` [s]."""
        L = self.layout
        shape = self.guideway.state_shape
        yv = y[L.vehicle]
        xc = y[L.controller].reshape(ctl.N_CHANNELS, ctl.N_ESTIMATOR)
        q = y[L.girder_q].reshape(shape)
        qd = y[L.girder_qd].reshape(shape)

        x = self.car_position(t) + self._offsets
        points = gw.modal_points(x, self.guideway)
        surf = gw.surface(points, x, q, qd, self.speed_m_s, self.irregularity)
        n_mag = veh.N_MAGNETS
        resp = veh.respond(yv, surf.w[:n_mag], surf.w[n_mag:], surf.wdot[n_mag:], self.vehicle)

        y_meas = ctl.measurements(resp.sensor_acc, resp.sensor_gap)
        dv = ctl.voltage(xc, y_meas, self.controller)

        dy = np.empty_like(y)
        dy[L.vehicle] = veh.derivatives(yv, resp, dv, self.vehicle)
        dy[L.controller] = ctl.derivatives(xc, y_meas, self.controller).ravel()
        if shape[1]:
            mag_points = gw.ModalPoints(*(a[:n_mag] for a in points))
            load = gw.modal_force(mag_points, resp.force, self.guideway)
            dy[L.girder_q] = qd.ravel()
            dy[L.girder_qd] = gw.modal_acceleration(q, qd, load, self.guideway).ravel()
        return dy, resp, dv, q

    def support_crossings(self, t0: float, t1: float) -> np.ndarray:
        """Sorted times in (t0, t1) [s] at which a magnet or sensor passes a span support.

        The girder line has a slope kink at every hinged support, so the surface rate
        seen by a moving point jumps there and the right-hand side is not smooth. A
        fixed-step solver that steps across such an instant loses its order; the
        monolithic RK4 engine splits its step there instead.
        """
        if not self.guideway.modes_active:
            return np.empty(0)
        L, v = self.guideway.span_length_m, self.speed_m_s
        x0 = self.car_position(t0) + self._offsets
        first = np.floor(x0 / L) + 1.0  # next support ahead of each point
        t = t0 + (first * L - x0) / v
        t = t[(t < t1) & (first >= 0) & (first <= self.guideway.n_spans)]
        return np.unique(t)

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.evaluate(t, y)[0]

    def sample(self, y: np.ndarray, resp: veh.VehicleResponse, dv: np.ndarray, q: np.ndarray) -> Sample:
        _, _, di = veh.split_state(y[self.layout.vehicle])
        return Sample(
            airgap=resp.magnet_gap,
            force=resp.force,
            sensor_gap=resp.sensor_gap,
            sensor_acc=resp.sensor_acc,
            carbody_acc=float(resp.qdd[0]),
            carbody_pitch_acc=float(resp.qdd[1]),
            bogie_acc=resp.qdd[2:6].copy(),
            current=di.copy(),
            voltage=dv,
            deflection_mid=gw.midspan_deflection(q, self.guideway),
            moment_mid=gw.midspan_moment(q, self.guideway),
        )
