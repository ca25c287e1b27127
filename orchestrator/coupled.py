"""The coupled vehicle + guideway + controller system in one state vector.

This wires the three unit modules together (it adds no equation of its own) for the
monolithic reference engine. State vector layout (``StateLayout``)::

    [ vehicle (28): q(10), qdot(10), di(8) | controller: 8 channels x n | girder q | girder qdot ]

with n = 5 estimator states per channel for UTM-01 (40 in all; for one span with 5 modes
that is 78 states, as in the paper, Sec. 2.6) and n = 2 for the PID controller. The
controller is the scenario's (orchestrator/controllers/choice.py): UTM-01's or the PID's
model module, the same equations as its FMU.

Evaluation order inside one right-hand side (there is no algebraic loop):
guideway surface -> vehicle forces and accelerations -> controller voltage
(direct feedthrough of the measured acceleration, for the PID also of the gap) -> current
rates and modal loads.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fmus.controller import maglev_controller_model as ctl  # the channel algebra (fuse) is any controller's
from fmus.guideway import maglev_guideway_model as gw
from fmus.maglev_fmu_support import jit
from fmus.vehicle import maglev_vehicle_model as veh
from orchestrator.controllers.choice import state_space as controller_state_space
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


# what coupled_rates writes into its ``response`` vector, in this order (name, size)
RESPONSE_LAYOUT = (
    ("acc", veh.N_DOF + veh.N_CIRCUITS),  # qdd (10) then the sensor accelerations H qdd (8)
    ("force", veh.N_MAGNETS),
    ("magnet_gap", veh.N_MAGNETS),
    ("sensor_gap", veh.N_CIRCUITS),
    ("sensor_gap_rate", veh.N_CIRCUITS),
    ("voltage", ctl.N_CHANNELS),
)
_ENDS = np.cumsum([n for _, n in RESPONSE_LAYOUT])
RESPONSE_SIZE = int(_ENDS[-1])
_ACC, _FORCE, _GAP, _SGAP, _SRATE, _VOLT = (int(e) for e in _ENDS)  # end of each block


@jit
def coupled_rates(
    y: np.ndarray,
    index: np.ndarray,
    phi: np.ndarray,
    dphi: np.ndarray,
    zr: np.ndarray,
    dzr: np.ndarray,
    speed_m_s: float,
    girder: tuple,
    vehicle: tuple,
    controller: tuple,
    dy: np.ndarray,
    response: np.ndarray,
) -> None:
    """dy/dt of the whole system into ``dy`` and the responses (``RESPONSE_LAYOUT``) into
    ``response``, from the unit kernels: guideway surface -> vehicle forces and
    accelerations -> controller voltage -> current rates and modal loads.

    ``girder = (has_modes, g0, n_g, damping, stiffness)``: whether the guideway has modes,
    where its q block starts and its size, and ``2 xi omega``, ``omega^2`` of the active
    modes ``index`` (positions in the q block); ``phi``, ``dphi`` (24, len(index)) their
    shapes at the 16 magnets then 8 sensors, ``zr``, ``dzr`` (24,) the irregularity there.
    ``vehicle``: ``FastVehicle.kernel``; ``controller``: ``tuple(ctl.fuse(...))`` of the
    scenario's controller (its states per channel are the rows of the fused matrix).
    """
    has_modes, g0, n_g, damping, stiffness = girder
    n_est = controller[0].shape[0]
    n_mag, nv, nc = veh.N_MAGNETS, veh.STATE_SIZE, ctl.N_CHANNELS * n_est
    yv = y[:nv]
    if has_modes:
        qa = y[g0 + index]
        qda = y[g0 + n_g + index]
        w, wdot, _vg = gw.surface_kernel(phi, dphi, qa, qda, speed_m_s, zr, dzr)
    else:
        w, wdot = zr.copy(), speed_m_s * dzr
    acc, force, dz, gap, gap_rate = veh.response_kernel(yv, w[:n_mag], w[n_mag:], wdot[n_mag:], vehicle)
    xc = np.ascontiguousarray(y[nv : nv + nc]).reshape((ctl.N_CHANNELS, n_est))
    both = ctl.rates_and_voltage(xc, acc[veh.N_DOF :], gap, controller)
    dv = np.ascontiguousarray(both[:, n_est])
    dy[:] = 0.0
    veh.derivatives_kernel(yv, acc, gap, gap_rate, dv, vehicle, dy[:nv])
    dy[nv : nv + nc] = np.ascontiguousarray(both[:, :n_est]).ravel()
    if has_modes:
        load = gw.active_modal_force(np.ascontiguousarray(phi[:n_mag]), force)
        dy[g0 + index] = qda
        dy[g0 + n_g + index] = gw.modal_rates(qa, qda, load, damping, stiffness)
    response[:_ACC] = acc
    response[_ACC:_FORCE] = force
    response[_FORCE:_GAP] = dz
    response[_GAP:_SGAP] = gap
    response[_SGAP:_SRATE] = gap_rate
    response[_SRATE:_VOLT] = dv


@jit
def rk4_kernel(
    y: np.ndarray, h: float, k1: np.ndarray, middle: tuple, end: tuple, speed_m_s: float, girder: tuple, vehicle, controller
) -> np.ndarray:
    """The stages k2..k4 of a classical RK4 step of ``h`` [s] from ``y`` with its first
    stage ``k1`` given, and the new state: :func:`coupled_rates` with the geometry
    arguments ``middle`` (at t + h/2) and ``end`` (at t + h)."""
    n = len(y)
    response = np.empty(RESPONSE_SIZE)
    k2, k3, k4 = np.empty(n), np.empty(n), np.empty(n)
    i, phi, dphi, zr, dzr = middle
    coupled_rates(y + 0.5 * h * k1, i, phi, dphi, zr, dzr, speed_m_s, girder, vehicle, controller, k2, response)
    coupled_rates(y + 0.5 * h * k2, i, phi, dphi, zr, dzr, speed_m_s, girder, vehicle, controller, k3, response)
    i, phi, dphi, zr, dzr = end
    coupled_rates(y + h * k3, i, phi, dphi, zr, dzr, speed_m_s, girder, vehicle, controller, k4, response)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def split_response(r: np.ndarray) -> tuple[veh.VehicleResponse, np.ndarray]:
    """The vehicle response and the voltages (views) in a response vector (rows) of
    :func:`coupled_rates` (``RESPONSE_LAYOUT``)."""
    resp = veh.VehicleResponse(
        qdd=r[..., : veh.N_DOF],
        force=r[..., _ACC:_FORCE],
        magnet_gap=r[..., _FORCE:_GAP],
        sensor_gap=r[..., _GAP:_SGAP],
        sensor_gap_rate=r[..., _SGAP:_SRATE],
        sensor_acc=r[..., veh.N_DOF : _ACC],
    )
    return resp, r[..., _SRATE:_VOLT]


class CoupledSystem:
    """Right-hand side of the whole system for the monolithic engine."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.vehicle = scenario.vehicle_params()
        self.guideway = scenario.guideway_params()
        self.controller = controller_state_space(scenario)  # UTM-01's or the PID's (a user FMU: refused)
        self.controller_states = self.controller.A.shape[0]  # per channel
        self.irregularity = scenario.irregularity()
        self.speed_m_s = scenario.speed_m_s
        self.start_x_m = scenario.start_x_m
        m = self.vehicle.matrices
        self._offsets = np.concatenate((m.magnet_x_m, m.sensor_x_m))  # 16 magnets then 8 sensors
        self._offset_min = float(self._offsets.min())
        self._offsets_rel = self._offsets - self._offset_min
        n_g = int(np.prod(self.guideway.state_shape))
        nv, nc = veh.STATE_SIZE, ctl.N_CHANNELS * self.controller_states
        self.layout = StateLayout(
            vehicle=slice(0, nv),
            controller=slice(nv, nv + nc),
            girder_q=slice(nv + nc, nv + nc + n_g),
            girder_qd=slice(nv + nc + n_g, nv + nc + 2 * n_g),
            size=nv + nc + 2 * n_g,
        )
        # fast path (evaluate): the model modules' precomputed forms, and the active spans
        self._fast_vehicle = self.vehicle.fast
        self._fused_controller = tuple(ctl.fuse(self.controller))
        p = self.guideway
        self._width = gw.window_width(float(self._offsets.max() - self._offsets.min()), p) if p.modes_active else 0
        # the window and one more span: the monitored one, or a neighbour when the monitored
        # span is inside the window (integrating any span is correct, it only costs)
        self._n_active = min(p.n_spans, self._width + 1) if p.modes_active else 0
        self._active_cache: dict[int, np.ndarray] = {}
        # the girder argument of coupled_rates, and its stand-ins on a rigid guideway
        n_active = self._n_active
        self._girder = (
            bool(n_active),
            self.layout.girder_q.start,
            n_g,
            *p.active_constants(n_active),
        )
        self._no_modes = (np.zeros(1, dtype=np.int64), np.zeros((len(self._offsets), 1)), np.zeros((len(self._offsets), 1)))
        self._geometry: dict[float, tuple] = {}  # time -> (arrays, row) of prepare_geometry

    # --- time-only geometry of the fast path ---------------------------------------------
    def _active_index(self, lo: int) -> np.ndarray:
        """Indices into the girder q block of the active modes for the window starting at ``lo``."""
        idx = self._active_cache.get(lo)
        if idx is None:
            p, w = self.guideway, self._width
            spans = list(range(lo, lo + w))
            if self._n_active > w:
                if p.monitor_span not in spans:
                    spans.append(p.monitor_span)
                else:
                    spans.append(lo - 1 if lo > 0 else lo + w)
            n = p.modes_active
            idx = (np.asarray(spans)[:, None] * n + np.arange(n)).ravel()
            self._active_cache[lo] = idx
        return idx

    def geometry(self, t: np.ndarray) -> tuple:
        """Everything the right-hand side needs that depends on time alone, at times ``t``
        (scalar or array): ``(active mode index, phi, dphi, z_r, dz_r/dx)`` of the 24 points
        (16 magnets then 8 sensors), stacked along the times for an array."""
        t = np.asarray(t, dtype=float)
        x = (self.start_x_m + self.speed_m_s * t)[..., None] + self._offsets
        lo, phi, dphi, zr, dzr = gw.point_geometry(x, self._width, self._n_active, self.guideway, self.irregularity)
        if lo is None:
            return None, None, None, zr, dzr
        if t.ndim == 0:
            index = self._active_index(lo)
        else:
            starts, where = np.unique(lo, return_inverse=True)
            index = np.array([self._active_index(int(v)) for v in starts])[where.reshape(t.shape)]
        return index, phi, dphi, zr, dzr

    def prepare_geometry(self, times: np.ndarray) -> None:
        """Compute the geometry at ``times`` at once (vectorised) for :meth:`kernel_geometry`
        to look up; replaces what an earlier call prepared."""
        times = np.asarray(times, dtype=float).ravel()
        index, phi, dphi, zr, dzr = self.geometry(times)
        if index is None:  # a rigid guideway: the kernel's stand-ins for the shapes
            k = len(times)
            index, phi, dphi = (np.repeat(a[None], k, axis=0) for a in self._no_modes)  # writable: one kernel type
        block = (index, phi, dphi, zr, dzr)
        self._geometry = dict(zip(times.tolist(), zip([block] * len(times), range(len(times)))))

    def initial_state(self) -> np.ndarray:
        """Static equilibrium on the rigid approach: every deviation is zero."""
        return np.zeros(self.layout.size)

    def car_position(self, t: float) -> float:
        return self.start_x_m + self.speed_m_s * t

    def evaluate(self, t: float, y: np.ndarray) -> tuple[np.ndarray, veh.VehicleResponse, np.ndarray, np.ndarray]:
        """``(dy/dt, vehicle response, voltages, girder q)`` at time ``t`` [s].

        The fast path of :meth:`evaluate_reference`: the same model functions in their
        precomputed forms (the compiled kernel :func:`coupled_rates`, see :meth:`rates`),
        on the active spans only (the window under the vehicle and the monitored span; see
        ``maglev_guideway_model``). Spans ahead of the vehicle are at rest, so their zero
        rates are exact; spans it has left get zero rates too, i.e. they are held: their
        free vibration never acts on the vehicle again and is not an output.
        """
        dy, r = self.rates(t, y)
        resp, dv = split_response(r)
        return dy, resp, dv, y[self.layout.girder_q].reshape(self.guideway.state_shape)

    def rates(self, t: float, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dy/dt, response vector)`` at time ``t`` [s] (:func:`coupled_rates`)."""
        dy = np.empty(len(y))
        response = np.empty(RESPONSE_SIZE)
        y = np.ascontiguousarray(y)  # a solver may pass a strided view (a column of its history)
        coupled_rates(y, *self.kernel_geometry(t), *self.kernel_constants, dy, response)
        return dy, response

    def kernel_geometry(self, t: float) -> tuple:
        """The geometry arguments of :func:`coupled_rates` at time ``t`` [s]: looked up if
        :meth:`prepare_geometry` computed them, else computed now."""
        found = self._geometry.get(t)
        if found is not None:
            (index, phi, dphi, zr, dzr), i = found
            return index[i], phi[i], dphi[i], zr[i], dzr[i]
        geo = self.geometry(t)
        if geo[0] is None:
            return (*self._no_modes, geo[3], geo[4])
        return geo

    @property
    def kernel_constants(self) -> tuple:
        """The constant arguments of :func:`coupled_rates` after the geometry."""
        return self.speed_m_s, self._girder, self._fast_vehicle.kernel, self._fused_controller

    def evaluate_reference(self, t: float, y: np.ndarray) -> tuple[np.ndarray, veh.VehicleResponse, np.ndarray, np.ndarray]:
        """:meth:`evaluate` the straightforward way, every span integrated (tests compare them)."""
        L = self.layout
        shape = self.guideway.state_shape
        yv = y[L.vehicle]
        xc = y[L.controller].reshape(ctl.N_CHANNELS, self.controller_states)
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
        # cheap pre-check: does any point's distance to the support ahead of it (which
        # repeats every L) shrink to zero within the window? (margin >> rounding)
        d0 = (self.car_position(t0) + self._offset_min) % L
        if v > 0 and t1 > t0 and (v * (t1 - t0) + 1e-9 < self._support_gap(d0)):
            return np.empty(0)
        x0 = self.car_position(t0) + self._offsets
        first = np.floor(x0 / L) + 1.0  # next support ahead of each point
        n_max = int(np.floor(v * (t1 - t0) / L)) + 1  # most supports one point can pass
        k = first + np.arange(n_max)[:, None]  # (n_max, points) the supports ahead, in order
        t = t0 + (k * L - x0) / v
        t = t[(t < t1) & (k >= 0) & (k <= self.guideway.n_spans)]
        return np.unique(t)

    def _support_gap(self, d0: float) -> float:
        """Shortest distance [m] from any point to the next support ahead, given the rearmost
        point is ``d0`` past a support (the offsets repeat modulo the span length)."""
        d = (d0 + self._offsets_rel) % self.guideway.span_length_m
        return float(self.guideway.span_length_m - d.max())

    def rhs(self, t: float, y: np.ndarray) -> np.ndarray:
        return self.rates(t, y)[0]

    def rk4_stages(self, y: np.ndarray, h: float, k1: np.ndarray, t_middle: float, t_end: float) -> np.ndarray:
        """The state after a classical RK4 step of ``h`` [s] from ``y`` with first stage
        ``k1``, the others evaluated at ``t_middle`` and ``t_end`` (:func:`rk4_kernel`)."""
        return rk4_kernel(y, h, k1, self.kernel_geometry(t_middle), self.kernel_geometry(t_end), *self.kernel_constants)

    def rates_reference(self, t: float, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`rates` from :meth:`evaluate_reference` (every span, the plain functions)."""
        dy, resp, dv, _q = self.evaluate_reference(t, y)
        parts = {**resp._asdict(), "acc": np.concatenate((resp.qdd, resp.sensor_acc)), "voltage": dv}
        return dy, np.concatenate([parts[name] for name, _ in RESPONSE_LAYOUT])

    def rk4_stages_reference(self, y: np.ndarray, h: float, k1: np.ndarray, t_middle: float, t_end: float) -> np.ndarray:
        """:meth:`rk4_stages` in plain Python with :meth:`rates_reference` (tests compare them)."""
        k2 = self.rates_reference(t_middle, y + 0.5 * h * k1)[0]
        k3 = self.rates_reference(t_middle, y + 0.5 * h * k2)[0]
        k4 = self.rates_reference(t_end, y + h * k3)[0]
        return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def sample(self, y: np.ndarray, resp: veh.VehicleResponse, dv: np.ndarray, q: np.ndarray) -> Sample:
        _, _, di = veh.split_state(y[self.layout.vehicle])
        p = self.guideway
        return sample_of(resp, dv, di.copy(), *gw.midspan_values(q[p.monitor_span], p))


def sample_of(
    resp: veh.VehicleResponse, dv: np.ndarray, current: np.ndarray, deflection: np.ndarray, moment: np.ndarray
) -> Sample:
    """The :class:`Sample` of a vehicle response, voltages, currents and the monitored span's
    midspan deflection and moment: of one instant, or of many (rows along a leading axis)."""
    return Sample(
        airgap=resp.magnet_gap,
        force=resp.force,
        sensor_gap=resp.sensor_gap,
        sensor_acc=resp.sensor_acc,
        carbody_acc=resp.qdd[..., 0],
        carbody_pitch_acc=resp.qdd[..., 1],
        bogie_acc=resp.qdd[..., 2:6],
        current=current,
        voltage=dv,
        deflection_mid=deflection,
        moment_mid=moment,
    )


class RowRecorder:
    """What the monolithic engine records per output step, as rows: the response vector of
    :func:`coupled_rates`, the circuit currents and the monitored span's modal coordinates
    (one copy into a preallocated array per step); :meth:`channels` turns them into the
    channels of ``results.CHANNELS`` at the end, the same quantities as
    :meth:`CoupledSystem.sample`."""

    def __init__(self, system: CoupledSystem, capacity: int) -> None:
        self.system = system
        L, p = system.layout, system.guideway
        self._current = slice(L.vehicle.start + 2 * veh.N_DOF, L.vehicle.stop)
        g0, n = L.girder_q.start + p.monitor_span * p.modes_active, p.modes_active
        self._monitored = slice(g0, g0 + n)
        self._c0, self._q0 = RESPONSE_SIZE, RESPONSE_SIZE + veh.N_CIRCUITS
        self.rows = np.full((capacity, self._q0 + n), np.nan)
        self.time = np.full(capacity, np.nan)
        self.n = 0

    def add(self, t: float, y: np.ndarray, response: np.ndarray) -> None:
        row = self.rows[self.n]
        row[: self._c0] = response
        row[self._c0 : self._q0] = y[self._current]
        row[self._q0 :] = y[self._monitored]
        self.time[self.n] = t
        self.n += 1

    def channels(self) -> dict[str, np.ndarray]:
        rows = self.rows[: self.n]
        resp, dv = split_response(rows[:, : self._c0])
        midspan = gw.midspan_values(rows[:, self._q0 :], self.system.guideway)
        return sample_of(resp, dv, rows[:, self._c0 : self._q0], *midspan)._asdict()
