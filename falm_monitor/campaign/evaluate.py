"""One run through the monitor's pipeline, then every detector at every threshold.

The telemetry goes in as the replay would read it from the demo's bags
(:func:`telemetry_arrays` makes the same messages, stamps and arrival order as
:func:`falm_monitor.sim.write_bags`; ``test/test_campaign.py`` checks the two
give the same samples), through :func:`falm_monitor.core.pipeline_batch.perturbations`
and the batch estimator.
"""

from __future__ import annotations

import numpy as np

from ..adapters.rotations import z_towards
from ..config.phases import floor_text
from ..core.association import Clock
from ..core.conversion import FieldArrays
from ..core.phases import sample_phases, settle_mask
from ..core.pipeline import MonitorPipeline
from ..core.pipeline_batch import estimate, perturbations
from ..measure import nominal
from ..sim import PHASES, T_GATE, Telemetry, Vehicle, simulate_many
from .detectors import Detector, Nis, RunData, default_detectors
from .runs import Label, Run, label_of

EPOCH = 1.7e9  # stamps of the simulated messages: EPOCH + t, as the demo's bags
RECEIVE_DELAY = 0.004  # s, as the demo's bags


def _stamps(t: np.ndarray) -> np.ndarray:
    """Header stamps as the bags carry them: (int32 sec, uint32 nanosec) read back."""
    sec = np.floor(t)
    nsec = np.round((t - sec) * 1e9)
    carry = nsec >= 1e9
    sec, nsec = np.where(carry, sec + 1, sec), np.where(carry, nsec - 1e9, nsec)
    return sec.astype(np.int32) + nsec.astype(np.uint32) * 1e-9


def telemetry_arrays(tel: Telemetry, pipe: MonitorPipeline
                     ) -> tuple[FieldArrays, FieldArrays, list]:
    """Return the state and reference messages of a run, and its phase messages.

    As :func:`~falm_monitor.sim.write_bags` writes them: nav_msgs/Odometry in
    frame ``moon`` with child ``lander`` (twist in the body frame), received
    4 ms after their stamps, state before reference at equal times, a phase
    message after both. Returns (state, reference, [(arrival number,
    payload)]).
    """
    from scipy.spatial.transform import Rotation

    from ..io.logs.simbags import encode_string

    n = len(tel.t)
    t = EPOCH + tel.t
    q = z_towards(tel.thrust_dir)
    body = Rotation.from_quat(q).inv()
    ph = tel.phase
    change = np.flatnonzero(np.diff(ph, prepend=-1) != 0)
    recv = np.round((t + RECEIVE_DELAY) * 1e9).astype(np.int64)
    # arrival order: by receive time, then state (0), reference (1), phase (3)
    ns = np.concatenate([recv, recv, recv[change]])
    which = np.concatenate([np.zeros(n, int), np.ones(n, int), np.full(len(change), 3)])
    order = np.lexsort((which, ns))
    seq = np.empty(len(ns), dtype=np.int64)
    seq[order] = np.arange(len(ns))
    stamps = _stamps(t)
    moon, lander = pipe.state.frames_table.code("moon"), pipe.state.frames_table.code("lander")

    def role(pos, vel, rows):
        return FieldArrays(seq[rows], stamps, np.ones(n, dtype=bool), pos=pos,
                           vel=body.apply(vel), quat=q, rate=np.zeros((n, 3)),
                           recv=recv * 1e-9, frame=np.full(n, moon),
                           child=np.full(n, lander))

    state = role(tel.nav_pos, tel.nav_vel, np.arange(n))
    ref = role(tel.ref_pos, tel.ref_vel, np.arange(n, 2 * n))
    phase = [(int(seq[2 * n + k]), encode_string(PHASES[int(ph[i])]))
             for k, i in enumerate(change)]
    return state, ref, phase


def model_arrays(tel: Telemetry, rows: np.ndarray, vehicle: Vehicle | None = None) -> dict:
    """Return what the Jacobian baseline linearises with at the telemetry ``rows``.

    The nominal closed loop (the run's nominal gains by phase, the nominal engine
    lag; the fault unknown), at the navigation state against the reference, with
    the mass known on board: ``u = m a_cmd``, the commanded force.
    """
    vehicle = vehicle or Vehicle()
    sc = tel.scenario
    w = np.where(tel.t[rows] < T_GATE, sc.w_brake, sc.w_term)
    a_cmd = (tel.ref_acc[rows] + (w * w)[:, None] * (tel.ref_pos[rows] - tel.nav_pos[rows])
             + (2.0 * sc.zeta * w)[:, None] * (tel.ref_vel[rows] - tel.nav_vel[rows]))
    weights = np.array([0.1] * 3 + [1.0] * 6)
    return {"u": tel.mass[rows][:, None] * a_cmd, "w": w, "tau": 0.25, "zeta": sc.zeta,
            "f_min": vehicle.throttle_min * vehicle.thrust_max, "f_max": vehicle.thrust_max,
            "weights": weights}


def run_data(tel: Telemetry, config) -> RunData:
    """Run one telemetry through a fresh pipeline (the replay's vectorised path)."""
    pipe = MonitorPipeline(config, clock=Clock.STAMP)
    state, ref, phase = telemetry_arrays(tel, pipe)
    p = perturbations(pipe.state, pipe.params, state, ref, final=True)
    if p is None:  # the simulated references are in stamp order: never
        raise RuntimeError("the simulated telemetry took the streaming path")
    res = estimate(pipe.state, pipe.params, p, phase)
    if res is None:
        raise RuntimeError(f"{tel.name}: no sample")
    return RunData(p, phase, res, config, model_arrays(tel, p.idx))


def whitened_config(scenarios, config, jobs: int = 1) -> tuple:
    """Return the configurations ``falm calibrate --whiten`` (and ``--phase-floors``) propose.

    Its rule on the campaign's calibration stream (never the scored runs): the
    nominal error's covariance S over the compared elements (unweighted, shrunk
    toward its diagonal by the independent samples the correlation time allows),
    W = S^(-1/2), the amplitude floor 1.25 times the whitened ||dX||'s 99.9th
    percentile, the warning floor the larger of a quarter of it and the median,
    the divergence limit for the campaign's false-alarm budget (``choose_limit``: above
    the nominal gates' transients too, so the settling no longer silences it),
    and warning_sigma for the campaign's false-warning budget. With
    ``--phase-floors`` besides: each guidance phase's floor from its own samples (the
    settling after each change left out and silenced), the divergence factor counted
    over the floor in force at each sample, the same W and warning. Returns (the
    configuration, the one with floors by phase, their figures).
    """
    from ..config import element_weights

    scenarios = list(scenarios)
    w_el = np.array(element_weights(config))
    raw, times, taus, seconds, phases = [], [], [], 0.0, []
    for tel in simulate_many(scenarios):
        d = run_data(tel, config)
        raw.append(d.p.dx / w_el)
        times.append(d.t)
        phases.append(sample_phases(d.p.seq, d.phase))
        taus.append(nominal.correlation_time(d.t, raw[-1]))
        seconds += float(d.t[-1] - d.t[0])
    tau = float(np.median([x for x in taus if x == x])) if taus else 1.0
    wh = nominal.whitening_of(np.concatenate(raw), seconds, tau)
    S, lam, W = wh["S"], wh["shrinkage"], wh["W"]
    norms = [np.linalg.norm(r @ W.T, axis=1) for r in raw]  # whitened ||dX|| of each run
    lv = nominal.proposed_levels(np.concatenate(norms))
    p999, floor = lv["norm_p999"], float(f"{lv['amplitude_floor']:.3g}")
    est = config.estimator
    counts = nominal.limit_counts(list(zip(times, norms)), floor, est.hold_s, est.clear_s)
    factor = nominal.choose_limit(counts, TARGET_PER_DESCENT * len(scenarios))
    factor = float(f"{factor:.3g}") if factor == factor else est.divergence_factor
    cfg = config.with_values(weights=[float(f"{v:.6g}") for v in W.ravel()],
                             amplitude_floor=floor, amplitude_limit=0.0,
                             divergence_factor=factor, phase_settle_divergence=False,
                             warning_floor=float(f"{max(floor / 4.0, lv['norm_p50']):.3g}"))
    sigma, _ = calibrate_warning(scenarios, cfg, jobs)
    if sigma is not None:
        cfg = cfg.with_values(warning_sigma=sigma)
    phased, by_phase = _phase_floors(cfg, times, norms, phases, len(scenarios))
    return cfg, phased, {
        "S": S.tolist(), "shrinkage": lam, "corr_s": tau, "norm_p999": p999,
        "amplitude_floor": floor, "divergence_factor": factor, "warning_sigma": sigma,
        "n_runs": len(scenarios), "by_phase": by_phase,
        "runs": "the nominal-flight calibration stream (seeded apart from the scored)"}


def _phase_floors(cfg, times, norms, phases, n_runs: int) -> tuple:
    """``falm calibrate --phase-floors``' rule over the calibration stream's whitened norms.

    Returns (``cfg`` with the floors by phase and their divergence factor, figures).
    """
    est = cfg.estimator
    muted = [settle_mask(t, ch, est.phase_settle_s) for t, (_, ch) in zip(times, phases)]
    floors, levels = nominal.proposed_phase_floors(
        np.concatenate(norms), np.concatenate([nm for nm, _ in phases]), np.concatenate(muted))
    runs = [(t, n, nm, m) for t, n, (nm, _), m in zip(times, norms, phases, muted)]
    factor, settle = nominal.limits_by_phase(runs, floors, est.amplitude_floor, est.hold_s,
                                             est.clear_s, TARGET_PER_DESCENT * n_runs)
    factor = factor if factor == factor else est.divergence_factor
    phased = cfg.with_values(phase_floors=floor_text(floors), divergence_factor=factor,
                             phase_settle_divergence=True, phase_settle_limit=settle)
    return phased, {"phase_floors": phased.estimator.phase_floors, "divergence_factor": factor,
                    "phase_settle_limit": settle, "phases": levels}


def nominal_covariance(scenarios, config) -> np.ndarray:
    """Covariance of dX over nominal training runs (for the chi-square baseline)."""
    dx = [run_data(tel, config).p.dx for tel in simulate_many(list(scenarios))]
    return Nis.fit(np.concatenate(dx))


#: false warnings per descent the campaign asks of the warning (1 per 100), and the
#: share of it the calibration runs may use (the margin is choose_sigma's)
TARGET_PER_DESCENT, CALIBRATION_SHARE = 0.01, 1.0
CALIBRATION_BUDGET = TARGET_PER_DESCENT * CALIBRATION_SHARE


def _warning_counts(scenarios, config) -> np.ndarray:
    """Level >= 1 rises of each run at each sigma of the grid, summed (a worker's part).

    Warnings from the slope test (``alpha / alpha_se`` above sigma for ``hold_s``)
    plus those that do not depend on sigma (alarms), counted once with the warning off.
    """
    est = config.estimator
    off = config.with_values(warning_sigma=0.0)
    total = np.zeros(len(nominal.SIGMAS), dtype=int)
    for tel in simulate_many(list(scenarios)):
        r = run_data(tel, config)
        res = r.result
        acc = res["accepted"]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = res["alpha"][acc] / res["alpha_se"][acc]
        eligible = res["valid"][acc] & (res["log_norm"][acc] > np.log(est.warning_floor))
        total += nominal.warning_counts(res["t"][acc], z, eligible, nominal.SIGMAS, est.hold_s,
                                        est.warning_clear_s)
        fresh = MonitorPipeline(off)
        other = estimate(fresh.state, fresh.params, r.p, r.phase)
        if other is not None:
            up = np.diff(np.concatenate([[0], other["level"][other["accepted"]] >= 1]).astype(
                np.int8))
            total += int((up > 0).sum())
    return total


def calibrate_warning(scenarios, config, jobs: int = 1) -> tuple[float | None, dict]:
    """Choose warning_sigma on runs of nominal flight (``falm calibrate``'s rule).

    At :data:`CALIBRATION_BUDGET` false warnings per descent: the smallest sigma of
    the grid that meets it on these runs, plus a margin
    (:func:`~falm_monitor.measure.nominal.choose_sigma`). None when none does.
    """
    scenarios = list(scenarios)
    parts = [scenarios[i:i + 25] for i in range(0, len(scenarios), 25)]
    if jobs > 1 and len(parts) > 1:
        from ..io import procs

        ctx = procs.spawn_context()
        with procs.pool(min(jobs, len(parts)), ctx) as pool:
            counts = sum(f.result() for f in [pool.submit(_warning_counts, p, config)
                                              for p in parts])
    else:
        counts = sum(_warning_counts(p, config) for p in parts)
    sigma = nominal.choose_sigma(counts, CALIBRATION_BUDGET * len(scenarios))
    sigma = sigma if sigma == sigma else None  # none met the budget: no calibrated point
    return sigma, {"n_runs": len(scenarios), "budget_per_descent": CALIBRATION_BUDGET,
                   "warning_sigma": sigma, "shipped": config.estimator.warning_sigma,
                   "runs": "nominal and benign-transient draws, seeded apart from the scored"}


def evaluate_runs(runs: list[Run], config, cov: np.ndarray,
                  detectors: list[Detector] | None = None,
                  warning_sigma: float | None = None, whitened=None, phased=None
                  ) -> list[dict]:
    """Simulate runs and return one record each: label and every detector's alarms.

    A record's ``alarms`` maps a detector's name to one array of rise times per
    threshold of its grid (simulated seconds). ``whitened``: the configuration with
    calibrate's full weight matrix (:func:`whitened_config`), run beside the shipped
    one. A process-pool worker runs this.
    """
    dets = detectors if detectors is not None else default_detectors(config, cov, warning_sigma,
                                                                      whitened, phased)
    out = []
    for run, tel in zip(runs, simulate_many([r.scenario for r in runs])):
        lab: Label = label_of(run, tel)
        data = run_data(tel, config)
        if whitened is not None:
            data.whitened = run_data(tel, whitened)
        if phased is not None:
            data.phased = run_data(tel, phased)
        alarms = {d.name: [d.alarms(data, float(th)) - EPOCH for th in d.grid]
                  for d in dets}
        out.append({"run": run.index, "kind": run.kind, "harmful": run.harmful,
                    "seed": run.scenario.seed,
                    "faults": [(f.kind, f.onset_s, f.magnitude, f.duration_s)
                               for f in run.scenario.faults],
                    "label": lab, "touchdown_speed": tel.touchdown_speed,
                    "tilt_deg": tel.tilt_deg, "miss_m": tel.miss, "alarms": alarms,
                    "n_samples": int(len(data.t))})
    return out
