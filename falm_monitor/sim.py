"""Flight-like powered lunar descent: the demo's and the detection campaign's telemetry.

The paper's telemetry is not public; this simulator makes the same kind of data
(navigation state and guidance reference of a descent), physically, without
being tuned to the paper's numbers. Many descents run at once
(:func:`simulate_many`, vectorised across runs); each run's noise comes from
its own generator, so a run is the same whatever it is simulated with.

Model (SI units, flat Moon, frame: x downrange, y crossrange, z altitude):

* 3-DOF point mass, ``g = 1.62 m/s^2`` down; mass 1470 kg at start, engine
  ``Isp = 315 s``, thrust magnitude limited to [0.2, 1] x 4400 N (throttle
  limits), thrust vector lagging the command with a first-order engine lag
  ``tau``, thrust dispersion (a bias and white noise on the delivered thrust).
* Start near 30 km altitude at 1.69 km/s horizontal speed (PDI of a
  Chandrayaan-like descent), dispersed by ``init_pos_sigma`` and
  ``init_vel_sigma`` per axis (1 sigma); guidance plans from where the vehicle
  is at powered-descent initiation.
* Reference (guidance) trajectory: a two-phase ZEM/ZEV optimal-guidance plan
  (zero-effort miss / velocity), braking to a high gate 800 m above and 500 m
  short of the site, then terminal descent to 30 m over the site at 1.5 m/s and a
  constant-rate descent to touchdown, flown open loop on the ideal model. It is
  what the ``reference`` topic publishes; ``phase`` says which phase it is in.
* Flight: the vehicle tracks the plan with a PD law ``a = a_ref + w^2 (r_ref -
  r_nav) + 2 zeta w (v_ref - v_nav)`` on its navigation estimate ``r_nav``:
  IMU dead reckoning with drifting accelerometer bias, corrected every second
  by a radar altimeter (altitude) and a Doppler velocimeter (horizontal
  velocity), a complementary filter; horizontal position is not observed, so it
  drifts slowly (the site miss, which the monitor cannot see). The ``state`` topic
  publishes the navigation estimate; ``truth`` the simulated truth.

Faults (:class:`Fault`) act from ``onset_s`` for ``duration_s``; each kind is a
:class:`FaultEffect` in :data:`FAULT_EFFECTS` (what ``magnitude`` means, and how
it changes the step's :class:`Effects`), and :func:`register_fault` adds kinds.

Failure mechanism of the demo's failed descent (documented, physical): with
engine lag ``tau`` the tracking loop ``tau s^3 + s^2 + 2 zeta w s + w^2`` is
stable only while ``w < 2 zeta / tau`` (Routh). The
engine response degrades (``tau`` 0.25 s -> 1.5 s, a throttle-valve fault) while
the terminal gain over-corrects (``w`` 0.6 -> 1.8 rad/s): the terminal loop is
unstable, the perturbation oscillates with growing amplitude, the throttle
saturates and the vehicle reaches the ground fast.

Outcome from the truth (:data:`LANDING`): a touchdown faster than 3 m/s or more
than 15 degrees off vertical is ``crashed``; one more than 100 m from the site
``missed``; none by the end of the simulation ``no touchdown``. Anything but
``landed`` is a failure, at the touchdown (or the end).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from .adapters.rotations import z_towards

G_MOON = 1.62
G0 = 9.80665


@dataclass(frozen=True)
class Vehicle:
    mass0: float = 1470.0  # kg
    thrust_max: float = 4400.0  # N
    throttle_min: float = 0.2
    isp: float = 315.0  # s


@dataclass
class Effects:
    """What the faults act on at one integration step, arrays over the runs.

    Each starts nominal (the run's own value) at every step; an active fault
    changes it where its mask is true. ``tau`` engine lag [s], ``w`` tracking
    bandwidth [rad/s], ``thrust_gain`` delivered / commanded thrust (a factor on
    the run's dispersion), ``accel_bias`` (S, 3) added to the measured
    acceleration [m/s^2], ``aiding`` whether the altimeter and velocimeter update
    the navigation this step.
    """

    tau: np.ndarray
    w: np.ndarray
    thrust_gain: np.ndarray
    accel_bias: np.ndarray
    aiding: np.ndarray


@dataclass(frozen=True)
class FaultEffect:
    """A kind of fault: its name, what ``magnitude`` means, and how it acts.

    ``apply(effects, active, magnitude)`` changes :class:`Effects` in place where
    the boolean array ``active`` is true (``magnitude`` is an array over runs).
    Register new kinds with :func:`register_fault`; they apply after the built-in
    ones, in registration order.
    """

    kind: str
    meaning: str
    apply: Callable[[Effects, np.ndarray, np.ndarray], None]


def _lag(e: Effects, on: np.ndarray, m: np.ndarray) -> None:
    e.tau = np.where(on, m, e.tau)


def _thrust_loss(e: Effects, on: np.ndarray, m: np.ndarray) -> None:
    e.thrust_gain = np.where(on, e.thrust_gain * (1.0 - m), e.thrust_gain)


def _accel_bias(e: Effects, on: np.ndarray, m: np.ndarray) -> None:
    e.accel_bias = e.accel_bias + np.where(on, m, 0.0)[:, None] * np.array([1.0, 0.0, 1.0])


def _dropout(e: Effects, on: np.ndarray, m: np.ndarray) -> None:
    e.aiding = e.aiding & ~on


def _gain(e: Effects, on: np.ndarray, m: np.ndarray) -> None:
    e.w = np.where(on, e.w * m, e.w)


def _benign(e: Effects, on: np.ndarray, m: np.ndarray) -> None:
    e.tau = np.where(on, m, e.tau)
    e.w = np.where(on, 1.25 * e.w, e.w)


#: The fault kinds, by name (:func:`register_fault` adds to it).
FAULT_EFFECTS: dict[str, FaultEffect] = {f.kind: f for f in (
    FaultEffect("benign_transient", "for duration_s the engine lag is this [s] and the "
                "gain 1.25 times: a bounded burst the loop recovers from", _benign),
    FaultEffect("engine_lag", "the engine's time constant becomes this [s] (nominal 0.25)",
                _lag),
    FaultEffect("gain_overcorrection", "the tracking gain w is multiplied by this", _gain),
    FaultEffect("thrust_loss", "the delivered thrust drops by this fraction", _thrust_loss),
    FaultEffect("accel_bias", "an accelerometer bias step of this [m/s^2] on x and z: "
                "navigation drift", _accel_bias),
    FaultEffect("altimeter_dropout", "unused: the altimeter and velocimeter stop updating "
                "navigation (dead reckoning only)", _dropout),
)}


def register_fault(effect: FaultEffect) -> None:
    """Add a fault kind (or replace one of the same name) for :func:`simulate_many`."""
    FAULT_EFFECTS[effect.kind] = effect


@dataclass(frozen=True)
class Fault:
    """One fault of a run: ``kind`` from ``onset_s`` for ``duration_s`` (inf: to the end)."""

    kind: str
    onset_s: float
    magnitude: float = 0.0
    duration_s: float = math.inf

    def __post_init__(self) -> None:
        if self.kind not in FAULT_EFFECTS:
            raise ValueError(f"unknown fault kind '{self.kind}'; known: "
                             f"{', '.join(FAULT_EFFECTS)} (register_fault adds one)")


@dataclass(frozen=True)
class Scenario:
    """One descent: its seed, dispersions, guidance gains and faults."""

    name: str
    seed: int
    tau: float = 0.25  # engine lag [s]
    thrust_bias: float = 0.0  # delivered / commanded - 1
    thrust_noise: float = 0.005  # white, relative
    w_brake: float = 0.08  # tracking bandwidth in braking [rad/s]
    w_term: float = 0.6  # terminal [rad/s]
    zeta: float = 0.8
    # white jitter on the published navigation state; 0: a filter's output is
    # smooth (its errors are correlated), as in flight telemetry
    nav_noise_pos: float = 0.0  # [m]
    nav_noise_vel: float = 0.0  # [m/s]
    init_pos_sigma: float = 50.0  # delivery dispersion at PDI, per axis [m]
    init_vel_sigma: float = 0.3  # [m/s]
    faults: tuple[Fault, ...] = ()


TERMINAL_FAULT = (Fault("engine_lag", 690.0, 1.5), Fault("gain_overcorrection", 690.0, 3.0))
SUCCESS = Scenario("successful", seed=11)
FAILED = Scenario("failed", seed=12, faults=TERMINAL_FAULT)
#: a thrust bias alone lands safely: its gate transient must not alarm
BIASED = Scenario("biased", seed=12, thrust_bias=-0.03)


@dataclass(frozen=True)
class Landing:
    """Thresholds of a successful touchdown (the truth decides the label)."""

    max_speed: float = 3.0  # m/s
    max_tilt_deg: float = 15.0  # thrust axis from vertical at touchdown
    max_miss: float = 100.0  # m from the site


LANDING = Landing()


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
    phase: np.ndarray | None = None  # guidance phase of each sample: 0, 1, 2
    tilt_deg: float = math.nan
    miss: float = math.nan
    ref_acc: np.ndarray | None = None  # the plan's thrust acceleration (for baselines)
    mass: np.ndarray | None = None  # the vehicle's mass [kg] (known on board: baselines)
    scenario: Scenario | None = None  # what was flown


R0 = np.array([0.0, 0.0, 30_000.0])
V0 = np.array([1690.0, 0.0, 0.0])
T_GATE = 680.0
T_LAND = 740.0
T_END = T_LAND + 40.0  # the plan holds the final descent rate after T_LAND
PHASES = ("braking", "terminal", "final")


def _site():
    x_land = V0[0] * T_GATE / 2.0 + 8_000.0
    gate = (np.array([x_land - 500.0, 0.0, 800.0]), np.array([12.0, 0.0, -14.0]))
    # terminal descent ends 30 m over the site at 1.5 m/s; then constant-rate descent
    land = (np.array([x_land, 0.0, 30.0]), np.array([0.0, 0.0, -1.5]))
    return gate, land


def _zem_zev(r, v, rf, vf, tgo):
    """ZEM/ZEV optimal control acceleration (gravity compensated through g), rows."""
    g = np.array([0.0, 0.0, -G_MOON])
    tgo = np.asarray(tgo, dtype=float)
    zem = rf - (r + v * tgo + 0.5 * g * tgo * tgo)
    zev = vf - (v + g * tgo)
    return 6.0 * zem / (tgo * tgo) - 2.0 * zev / tgo


def _limit(f: np.ndarray, vehicle: Vehicle) -> np.ndarray:
    """Thrust force rows clipped to the throttle range."""
    mag = np.linalg.norm(f, axis=-1, keepdims=True)
    lim = np.clip(mag, vehicle.throttle_min * vehicle.thrust_max, vehicle.thrust_max)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(mag > 0, f * (lim / mag), f)


def _phase_of(t: np.ndarray | float):
    return np.where(t < T_GATE, 0, np.where(t < T_LAND - 1.0, 1, 2))


def plan(dt: float = 0.02, vehicle: Vehicle = Vehicle(), r0=None, v0=None):
    """Return the guidance plan (t, r_ref, v_ref, a_ref): ZEM/ZEV on the ideal model.

    Braking to the high gate until ``T_GATE``, terminal descent to the site until
    ``T_LAND``, then a constant 1.5 m/s descent until the flight touches down.
    ``r0``/``v0`` (3,) or (R, 3): where it starts (default the nominal PDI); with
    rows, one plan per row (shapes (n,) and (n, R, 3)).
    """
    r = np.atleast_2d(R0 if r0 is None else np.asarray(r0, float)).copy()
    v = np.atleast_2d(V0 if v0 is None else np.asarray(v0, float)).copy()
    one = r0 is None or np.ndim(r0) == 1
    (rg, vg), (rl, vl) = _site()
    n = int(round(T_END / dt)) + 1
    t = np.arange(n) * dt
    m = np.full((len(r), 1), vehicle.mass0)
    R, V, A = (np.zeros((n, len(r), 3)) for _ in range(3))
    g = np.array([0.0, 0.0, -G_MOON])
    for k in range(n):
        tk = t[k]
        if tk < T_GATE:
            a = _zem_zev(r, v, rg, vg, max(T_GATE - tk, 2.0))
        elif tk < T_LAND - 1.0:
            a = _zem_zev(r, v, rl, vl, T_LAND - tk)
        else:  # hold the final descent rate: thrust balances gravity, damp the rest
            a = -g + 1.0 * (vl - v)
        f = _limit(m * a, vehicle)  # the thrust acceleration, then the throttle limits
        acc = f / m + g
        R[k], V[k], A[k] = r, v, acc - g
        r = r + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
        m = m - np.linalg.norm(f, axis=1, keepdims=True) / (vehicle.isp * G0) * dt
    if one:
        return t, R[:, 0], V[:, 0], A[:, 0]
    return t, R, V, A


def _schedules(scenarios: list[Scenario], kind: str):
    """Per run: onset, end and magnitude of its fault of ``kind`` (inf onset: none)."""
    on = np.full(len(scenarios), np.inf)
    end = np.full(len(scenarios), np.inf)
    mag = np.zeros(len(scenarios))
    for i, sc in enumerate(scenarios):
        for f in sc.faults:
            if f.kind == kind:
                on[i], end[i], mag[i] = f.onset_s, f.onset_s + f.duration_s, f.magnitude
    return on, end, mag


def _noise(sc: Scenario, n: int, n_alt: int):
    """Return a run's own random draws (its generator alone: batching cannot change them)."""
    rng = np.random.default_rng(sc.seed)
    return {"r0": rng.normal(0.0, sc.init_pos_sigma, 3),
            "v0": rng.normal(0.0, sc.init_vel_sigma, 3),
            "bias0": rng.normal(0.0, 2e-4, 3), "thrust": rng.standard_normal(n),
            "bias_rw": rng.normal(0.0, 2e-6, (n, 3)), "acc": rng.normal(0.0, 2e-3, (n, 3)),
            "alt": rng.normal(0.0, 0.5, n_alt), "dop": rng.normal(0.0, 0.05, (n_alt, 3)),
            "nav_pos": rng.standard_normal((n, 3)),
            "nav_vel": rng.standard_normal((n, 3))}


def simulate_many(scenarios: list[Scenario], rate_hz: float = 10.0, dt: float = 0.02,
                  vehicle: Vehicle = Vehicle()) -> list[Telemetry]:
    """Fly several scenarios at once (vectorised across runs); one Telemetry each."""
    S = len(scenarios)
    if S == 0:
        return []
    n = int(round(T_END / dt)) + 1
    alt_every = int(round(1.0 / dt))
    noise = [_noise(sc, n, n // alt_every + 1) for sc in scenarios]
    stack = {k: np.stack([z[k] for z in noise]) for k in noise[0]}
    r = R0 + stack["r0"]
    v = V0 + stack["v0"]
    t, Rr, Vr, Ar = plan(dt, vehicle, r, v)  # guidance plans from where it is at PDI
    par = {k: np.array([getattr(sc, k) for sc in scenarios]) for k in
           ("tau", "thrust_bias", "thrust_noise", "w_brake", "w_term", "zeta", "nav_noise_pos",
            "nav_noise_vel")}
    kinds = sorted({f.kind for sc in scenarios for f in sc.faults},
                   key=list(FAULT_EFFECTS).index)
    sch = {k: _schedules(scenarios, k) for k in kinds}
    g = np.array([0.0, 0.0, -G_MOON])
    m = np.full((S, 1), vehicle.mass0)
    f = m * Ar[0]
    r_nav, v_nav = r.copy(), v.copy()
    acc_bias = stack["bias0"].copy()
    every = max(1, int(round(1.0 / (rate_hz * dt))))
    n_out = (n - 1) // every + 1
    out = {k: np.full((n_out, S, 3), np.nan) for k in ("tp", "tv", "np", "nv", "rp", "rv", "dir")}
    out["thr"], out["mass"] = np.full((n_out, S), np.nan), np.full((n_out, S), np.nan)
    alive = np.ones(S, dtype=bool)
    zero3, aiding = np.zeros((S, 3)), np.ones(S, dtype=bool)
    td_t, td_v = np.full(S, np.nan), np.full(S, np.nan)
    td_pos, td_dir = np.full((S, 3), np.nan), np.full((S, 3), np.nan)
    idx = np.arange(S)
    for k in range(n):
        tk = t[k]

        eff = Effects(par["tau"], par["w_brake"] if tk < T_GATE else par["w_term"],
                      np.ones(S), zero3, aiding)
        for kind in kinds:
            on, end, mag = sch[kind]
            FAULT_EFFECTS[kind].apply(eff, (tk >= on) & (tk < end), mag)
        w = eff.w
        a_cmd = (Ar[k] + (w * w)[:, None] * (Rr[k] - r_nav)
                 + (2.0 * par["zeta"] * w)[:, None] * (Vr[k] - v_nav))
        f_cmd = _limit(m * a_cmd, vehicle)
        f = f + (f_cmd - f) * (dt / np.maximum(eff.tau, dt))[:, None]  # engine lag
        gain = (1.0 + par["thrust_bias"] + par["thrust_noise"] * stack["thrust"][:, k]) * \
            eff.thrust_gain
        delivered = f * gain[:, None]
        acc = delivered / m + g
        if k % every == 0:
            _record(out, k // every, alive, k, r, v, r_nav, v_nav, Rr[k], Vr[k], f, m, par,
                    stack, vehicle)
        r = r + v * dt + 0.5 * acc * dt * dt
        v = v + acc * dt
        m = m - np.linalg.norm(delivered, axis=1, keepdims=True) / (vehicle.isp * G0) * dt
        acc_bias = acc_bias + stack["bias_rw"][:, k] * math.sqrt(dt)
        r_nav, v_nav = _navigate(r_nav, v_nav, acc - g + acc_bias + eff.accel_bias
                                 + stack["acc"][:, k], dt)
        if k % alt_every == 0:  # radar altimeter and Doppler velocimeter, 1 Hz
            _aid(r_nav, v_nav, r, v, stack, k // alt_every, eff.aiding)
        down = alive & (r[:, 2] <= 0.0)
        if down.any():
            td_t[down] = tk + dt
            td_v[down] = np.linalg.norm(v[down], axis=1)
            td_pos[down], td_dir[down] = r[down], f[down]
            alive &= ~down
            if not alive.any():
                break
    return [_telemetry(sc, i, t, every, out, td_t, td_v, td_pos, td_dir, Ar)
            for i, sc in zip(idx, scenarios)]


def _record(out: dict, j: int, live: np.ndarray, k: int, r, v, r_nav, v_nav, r_ref, v_ref, f,
            m, par: dict, stack: dict, vehicle: Vehicle) -> None:
    """Sample step ``k`` into output row ``j`` for the runs still flying."""
    out["tp"][j, live], out["tv"][j, live] = r[live], v[live]
    out["np"][j, live] = r_nav[live] + par["nav_noise_pos"][live, None] * stack["nav_pos"][live, k]
    out["nv"][j, live] = v_nav[live] + par["nav_noise_vel"][live, None] * stack["nav_vel"][live, k]
    out["rp"][j, live], out["rv"][j, live] = r_ref[live], v_ref[live]
    out["dir"][j, live] = f[live]
    out["thr"][j, live] = np.linalg.norm(f[live], axis=1) / vehicle.thrust_max
    out["mass"][j, live] = m[live, 0]


def _navigate(r_nav: np.ndarray, v_nav: np.ndarray, acc_meas: np.ndarray, dt: float):
    """Dead-reckon one step with the measured (biased) thrust acceleration."""
    a_nav = acc_meas + np.array([0.0, 0.0, -G_MOON])
    return r_nav + v_nav * dt + 0.5 * a_nav * dt * dt, v_nav + a_nav * dt


def _aid(r_nav, v_nav, r, v, stack: dict, i: int, upd: np.ndarray) -> None:
    """Apply the 1 Hz aiding in place: altimeter on altitude, Doppler on velocity."""
    meas = r[:, 2] + stack["alt"][:, i]
    r_nav[upd, 2] += 0.3 * (meas[upd] - r_nav[upd, 2])
    v_nav[upd, 2] += 0.05 * (meas[upd] - r_nav[upd, 2])
    dop = v + stack["dop"][:, i]
    v_nav[upd, :2] += 0.1 * (dop[upd, :2] - v_nav[upd, :2])


def _telemetry(sc, i, t, every, out, td_t, td_v, td_pos, td_dir, Ar) -> Telemetry:
    thr = out["thr"]
    ts = t[::every][:len(thr)]
    keep = np.isfinite(thr[:, i])
    site = _site()[1][0]
    miss = float(np.linalg.norm(td_pos[i, :2] - site[:2])) if np.isfinite(td_t[i]) else math.nan
    d = td_dir[i]
    tilt = float(np.degrees(np.arccos(np.clip(d[2] / (np.linalg.norm(d) or 1.0), -1, 1)))) \
        if np.isfinite(td_t[i]) else math.nan
    speed = float(td_v[i])
    hard = not (speed <= LANDING.max_speed and tilt <= LANDING.max_tilt_deg)
    if math.isnan(td_t[i]):
        outcome = "no touchdown"
    else:
        outcome = "crashed" if hard else ("missed" if not miss <= LANDING.max_miss else "landed")
    events: dict[str, float] = {"touchdown": float(td_t[i]), "gate": T_GATE}
    for fl in sc.faults:
        events.setdefault(f"fault_{fl.kind}", fl.onset_s)
    if sc.faults:
        events["fault"] = min(fl.onset_s for fl in sc.faults)
    tt = ts[keep]
    return Telemetry(sc.name, tt, out["tp"][keep, i], out["tv"][keep, i], out["np"][keep, i],
                     out["nv"][keep, i], out["rp"][keep, i], out["rv"][keep, i],
                     out["dir"][keep, i], thr[keep, i], float(td_t[i]), speed, outcome, events,
                     _phase_of(tt), tilt, miss, Ar[::every][:len(thr)][keep][:, i],
                     out["mass"][keep, i], sc)


def simulate(sc: Scenario, rate_hz: float = 10.0, dt: float = 0.02,
             vehicle: Vehicle = Vehicle()) -> Telemetry:
    """Fly one scenario against its plan; sample truth, navigation and reference."""
    return simulate_many([sc], rate_hz, dt, vehicle)[0]


def write_bags(tel: Telemetry, path, storage: str = "mcap", epoch: float = 1.7e9):
    """Write a descent as a ROS 2 bag (state, reference, truth and phase topics).

    Topics ``/lander/state``, ``/lander/reference``, ``/lander/truth`` and
    ``/lander/phase``. nav_msgs/Odometry as REP 105 has it: pose in the ``moon``
    frame, twist in the body (child) frame, so the velocity is rotated into the
    body by the attitude.
    ``/lander/phase`` (std_msgs/String) is published at each guidance phase change.
    """
    from scipy.spatial.transform import Rotation

    from .io.logs.simbags import OdometrySeries, write_odometry_bag

    t = epoch + tel.t
    q = z_towards(tel.thrust_dir)
    body = Rotation.from_quat(q).inv()  # Odometry's twist is in the child (body) frame

    def series(pos, vel):
        return OdometrySeries(t, pos, body.apply(vel), q)

    topics = {
        "/lander/state": series(tel.nav_pos, tel.nav_vel),
        "/lander/reference": series(tel.ref_pos, tel.ref_vel),
        "/lander/truth": series(tel.truth_pos, tel.truth_vel),
    }
    ph = tel.phase if tel.phase is not None else _phase_of(tel.t)
    change = np.flatnonzero(np.diff(ph, prepend=-1) != 0)
    phases = [(float(t[i]), PHASES[int(ph[i])]) for i in change]
    return write_odometry_bag(path, topics, storage=storage, receive_delay_s=0.004,
                              strings={"/lander/phase": phases})


def dispersed(base: Scenario, seed: int, **changes) -> Scenario:
    """Return ``base`` with another seed and changes (the campaign's runs)."""
    return replace(base, seed=seed, **changes)
