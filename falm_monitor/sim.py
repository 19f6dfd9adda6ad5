"""Flight-like powered lunar descent: the demo's telemetry source.

The paper's telemetry is not public; this simulator makes the same kind of data
(navigation state and guidance reference of a descent), physically, without
being tuned to the paper's numbers.

Model (SI units, flat Moon, frame: x downrange, y crossrange, z altitude):

* 3-DOF point mass, ``g = 1.62 m/s^2`` down; mass 1470 kg at start, engine
  ``Isp = 315 s``, thrust magnitude limited to [0.2, 1] x 4400 N (throttle
  limits), thrust vector lagging the command with a first-order engine lag
  ``tau``, thrust dispersion (a bias and white noise on the delivered thrust).
* Start near 30 km altitude at 1.69 km/s horizontal speed (PDI of a
  Chandrayaan-like descent), dispersed by 50 m and 0.3 m/s per axis (1 sigma).
* Reference (guidance) trajectory: a two-phase ZEM/ZEV optimal-guidance plan
  (zero-effort miss / velocity), braking to a high gate 800 m above and 500 m
  short of the site, then terminal descent to 30 m over the site at 1.5 m/s and a
  constant-rate descent to touchdown, flown open loop on the ideal model. It is
  what the ``reference`` topic publishes.
* Flight: the vehicle tracks the plan with a PD law ``a = a_ref + w^2 (r_ref -
  r_nav) + 2 zeta w (v_ref - v_nav)`` on its navigation estimate ``r_nav``:
  IMU dead reckoning with drifting accelerometer bias, corrected by a radar
  altimeter every second (a complementary filter). The ``state`` topic
  publishes the navigation estimate; ``truth`` the simulated truth.

Failure mechanism (documented, physical): with engine lag ``tau`` the tracking
loop ``tau s^3 + s^2 + 2 zeta w s + w^2`` is stable only while ``w < 2 zeta / tau``
(Routh). In the failed descent the engine response degrades (``tau`` 0.25 s ->
1.1 s, a throttle-valve fault) and the terminal guidance gain is scheduled up to
over-correct the remaining dispersion (``w`` 0.6 -> 1.8 rad/s), so the terminal
loop is unstable: the perturbation oscillates with growing amplitude, the throttle
saturates and the vehicle reaches the ground fast. Earlier (about 290-320 s) a
smaller guidance-engine interaction (a re-targeting gain bump during a lag
transient) gives a bounded burst of growth that the loop recovers from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

G_MOON = 1.62
G0 = 9.80665


@dataclass(frozen=True)
class Vehicle:
    mass0: float = 1470.0  # kg
    thrust_max: float = 4400.0  # N
    throttle_min: float = 0.2
    isp: float = 315.0  # s


@dataclass(frozen=True)
class Scenario:
    """One descent: its faults and the guidance gains, all documented in the module."""

    name: str
    seed: int
    tau: float = 0.25  # engine lag [s]
    thrust_bias: float = 0.0  # delivered / commanded - 1
    thrust_noise: float = 0.005  # white, relative
    w_brake: float = 0.08  # tracking bandwidth in braking [rad/s]
    w_term: float = 0.6  # terminal [rad/s]
    zeta: float = 0.8
    fault_time: float | None = None  # terminal fault: tau -> tau_fault, w -> w_fault
    tau_fault: float = 1.5
    w_fault: float = 1.8
    # white jitter on the published navigation state; 0: a filter's output is
    # smooth (its errors are correlated), as in flight telemetry
    nav_noise_pos: float = 0.0  # [m]
    nav_noise_vel: float = 0.0  # [m/s]
    # delivery dispersion at powered-descent initiation (per axis, 1 sigma)
    init_pos_sigma: float = 50.0  # [m]
    init_vel_sigma: float = 0.3  # [m/s]
    anomaly: tuple[float, float] | None = None  # (start, end) of the early interaction
    tau_anomaly: float = 2.4
    w_anomaly: float = 0.75


SUCCESS = Scenario("successful", seed=11)
FAILED = Scenario("failed", seed=12, thrust_bias=-0.03, fault_time=690.0,
                  anomaly=(290.0, 318.0))


@dataclass
class Telemetry:
    """Sampled descent: t (N,), and (N, 3) truth, navigation and reference arrays."""

    name: str
    t: np.ndarray
    truth_pos: np.ndarray
    truth_vel: np.ndarray
    nav_pos: np.ndarray
    nav_vel: np.ndarray
    ref_pos: np.ndarray
    ref_vel: np.ndarray
    thrust_dir: np.ndarray
    throttle: np.ndarray
    touchdown_t: float
    touchdown_speed: float
    outcome: str
    events: dict = field(default_factory=dict)


def _zem_zev(r, v, rf, vf, tgo):
    """ZEM/ZEV optimal control acceleration (gravity compensated through g)."""
    g = np.array([0.0, 0.0, -G_MOON])
    zem = rf - (r + v * tgo + 0.5 * g * tgo * tgo)
    zev = vf - (v + g * tgo)
    return 6.0 * zem / (tgo * tgo) - 2.0 * zev / tgo


R0 = np.array([0.0, 0.0, 30_000.0])
V0 = np.array([1690.0, 0.0, 0.0])
T_GATE = 680.0
T_LAND = 740.0


def _site():
    x_land = V0[0] * T_GATE / 2.0 + 8_000.0
    gate = (np.array([x_land - 500.0, 0.0, 800.0]), np.array([12.0, 0.0, -14.0]))
    # terminal descent ends 30 m over the site at 1.5 m/s; then constant-rate descent
    land = (np.array([x_land, 0.0, 30.0]), np.array([0.0, 0.0, -1.5]))
    return gate, land


def _quat_from_dir(d: np.ndarray) -> np.ndarray:
    """Body z-axis along the thrust direction (x, y, z, w)."""
    z = np.array([0.0, 0.0, 1.0])
    d = d / (np.linalg.norm(d) or 1.0)
    axis = np.cross(z, d)
    s = np.linalg.norm(axis)
    c = float(np.dot(z, d))
    if s < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    ang = math.atan2(s, c)
    axis = axis / s * math.sin(ang / 2)
    return np.array([axis[0], axis[1], axis[2], math.cos(ang / 2)])


T_END = T_LAND + 40.0  # the plan holds the final descent rate after T_LAND


def plan(dt: float = 0.02, vehicle: Vehicle = Vehicle()):
    """Return the guidance plan (t, r_ref, v_ref, a_ref): ZEM/ZEV on the ideal model.

    Braking to the high gate until ``T_GATE``, terminal descent to the site until
    ``T_LAND``, then a constant 1.5 m/s descent until the flight touches down.
    """
    (rg, vg), (rl, vl) = _site()
    n = int(round(T_END / dt)) + 1
    t = np.arange(n) * dt
    r, v, m = R0.copy(), V0.copy(), vehicle.mass0
    R, V, A = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    g = np.array([0.0, 0.0, -G_MOON])
    for k in range(n):
        tk = t[k]
        if tk < T_GATE:
            a = _zem_zev(r, v, rg, vg, max(T_GATE - tk, 2.0))
        elif tk < T_LAND - 1.0:
            a = _zem_zev(r, v, rl, vl, T_LAND - tk)
        else:  # hold the final descent rate: thrust balances gravity, damp the rest
            a = -g + 1.0 * (vl - v)
        f = m * a  # ZEM/ZEV returns the thrust acceleration; then the throttle limits
        mag = np.linalg.norm(f)
        lim = np.clip(mag, vehicle.throttle_min * vehicle.thrust_max, vehicle.thrust_max)
        f = f * (lim / mag) if mag > 0 else f
        acc = f / m + g
        R[k], V[k], A[k] = r, v, acc - g
        r = r + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
        m -= lim / (vehicle.isp * G0) * dt
    return t, R, V, A


def simulate(sc: Scenario, rate_hz: float = 10.0, dt: float = 0.02,
             vehicle: Vehicle = Vehicle()) -> Telemetry:
    """Fly one scenario against the plan; sample truth, navigation and reference."""
    rng = np.random.default_rng(sc.seed)
    t, Rr, Vr, Ar = plan(dt, vehicle)
    n = len(t)
    g = np.array([0.0, 0.0, -G_MOON])
    # the descent starts from a dispersed state (orbit determination, delivery)
    r = R0 + rng.normal(0.0, sc.init_pos_sigma, 3)
    v = V0 + rng.normal(0.0, sc.init_vel_sigma, 3)
    m = vehicle.mass0
    f = vehicle.mass0 * (Ar[0])  # engine state: the delivered thrust force
    # navigation: dead reckoning from biased accelerometers + altimeter updates
    r_nav, v_nav = r.copy(), v.copy()
    acc_bias = rng.normal(0.0, 2e-4, 3)
    every = max(1, int(round(1.0 / (rate_hz * dt))))
    out = {k: [] for k in ("t", "tp", "tv", "np", "nv", "rp", "rv", "dir", "thr")}
    touchdown_t, touchdown_speed = math.nan, math.nan
    events: dict[str, float] = {}
    for k in range(n):
        tk = t[k]
        tau, w = sc.tau, (sc.w_brake if tk < T_GATE else sc.w_term)
        if sc.anomaly and sc.anomaly[0] <= tk < sc.anomaly[1]:
            tau, w = sc.tau_anomaly, sc.w_anomaly
        if sc.fault_time is not None and tk >= sc.fault_time:
            tau, w = sc.tau_fault, sc.w_fault
        a_cmd = Ar[k] + w * w * (Rr[k] - r_nav) + 2.0 * sc.zeta * w * (Vr[k] - v_nav)
        f_cmd = m * a_cmd  # a_cmd is a thrust acceleration (gravity is in the plan)
        mag = np.linalg.norm(f_cmd)
        lim = np.clip(mag, vehicle.throttle_min * vehicle.thrust_max, vehicle.thrust_max)
        f_cmd = f_cmd * (lim / mag) if mag > 0 else f_cmd
        f = f + (f_cmd - f) * (dt / max(tau, dt))  # engine lag
        delivered = f * (1.0 + sc.thrust_bias + sc.thrust_noise * rng.standard_normal())
        acc = delivered / m + g
        if k % every == 0:
            out["t"].append(tk)
            out["tp"].append(r.copy())
            out["tv"].append(v.copy())
            out["np"].append(r_nav + rng.normal(0.0, sc.nav_noise_pos, 3))
            out["nv"].append(v_nav + rng.normal(0.0, sc.nav_noise_vel, 3))
            out["rp"].append(Rr[k])
            out["rv"].append(Vr[k])
            out["dir"].append(f.copy())
            out["thr"].append(np.linalg.norm(f) / vehicle.thrust_max)
        r = r + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
        m -= np.linalg.norm(delivered) / (vehicle.isp * G0) * dt
        # navigation propagation with the measured (biased) acceleration
        acc_bias += rng.normal(0.0, 2e-6, 3) * math.sqrt(dt)
        acc_meas = acc - g + acc_bias + rng.normal(0.0, 2e-3, 3)
        a_nav = acc_meas + g
        r_nav = r_nav + v_nav * dt + 0.5 * a_nav * dt * dt
        v_nav = v_nav + a_nav * dt
        if k % int(round(1.0 / dt)) == 0:  # radar altimeter, 1 Hz, whole descent
            meas = r[2] + rng.normal(0.0, 0.5)
            r_nav[2] += 0.3 * (meas - r_nav[2])
            v_nav[2] += 0.05 * (meas - r_nav[2])
        if r[2] <= 0.0:
            touchdown_t = float(tk + dt)
            touchdown_speed = float(np.linalg.norm(v))
            break
    outcome = "landed" if touchdown_speed <= 3.0 else "crashed"
    if math.isnan(touchdown_t):
        outcome = "no touchdown"
    events["touchdown"] = touchdown_t
    if sc.fault_time is not None:
        events["terminal_fault"] = sc.fault_time
    if sc.anomaly:
        events["anomaly_start"], events["anomaly_end"] = sc.anomaly
    arr = {k: np.array(v) for k, v in out.items()}
    dirs = arr["dir"]
    return Telemetry(sc.name, arr["t"], arr["tp"], arr["tv"], arr["np"], arr["nv"], arr["rp"],
                     arr["rv"], dirs, arr["thr"], touchdown_t, touchdown_speed, outcome, events)


def quaternions(dirs: np.ndarray) -> np.ndarray:
    """Attitude quaternions (N, 4) with the body z-axis along each thrust vector."""
    return np.array([_quat_from_dir(d) for d in dirs])


def write_bags(tel: Telemetry, path, storage: str = "mcap", epoch: float = 1.7e9):
    """Write a descent as a ROS 2 bag: /lander/state, /lander/reference, /lander/truth.

    nav_msgs/Odometry as REP 105 has it: pose in the ``moon`` frame, twist in the
    body (child) frame, so the velocity is rotated into the body by the attitude.
    """
    from scipy.spatial.transform import Rotation

    from .bagio import OdometrySeries, write_odometry_bag

    t = epoch + tel.t
    q = quaternions(tel.thrust_dir)
    body = Rotation.from_quat(q).inv()  # Odometry's twist is in the child (body) frame

    def series(pos, vel):
        return OdometrySeries(t, pos, body.apply(vel), q)

    topics = {
        "/lander/state": series(tel.nav_pos, tel.nav_vel),
        "/lander/reference": series(tel.ref_pos, tel.ref_vel),
        "/lander/truth": series(tel.truth_pos, tel.truth_vel),
    }
    return write_odometry_bag(path, topics, storage=storage, receive_delay_s=0.004)
