"""``falm calibrate LOG...``: the monitor's settings measured on nominal logs.

Each log goes through the replay's own pipeline (same options, same time
association, dX with unit weights); then, per component, the nominal error scale
(RMS per element) and correlation time (autocorrelation at 1/e) are measured,
and the settings proposed:

* ``weights``: 1 / scale (or 1 / tolerance with ``--tolerance``): the nominal
  error then has unit RMS per element (or 1 means "at tolerance");
* ``amplitude_floor``: 1.25 times the nominal ``||dX||``'s 99.9th percentile (with
  tolerances, 1 if the nominal error stays inside them); ``warning_floor`` the
  larger of a quarter of it and the nominal median;
* ``window_s``: four times the longest correlation time, 5-120 s (the warning
  tells growth from wander only over a window longer than the wander);
* ``noise_corr_s``: 0 (the warning measures the error's correlation online);
* ``warning_sigma``: half a sigma above the smallest that gives at most the
  chosen false-warning rate on the calibration logs;
* with ``--phase-floors``: ``phase_floors`` (each guidance phase's floor from its own
  samples, the settling after a change left out), the divergence factor over the
  floor in force, and ``phase_settle_limit`` (the settling's own limit).

A log whose error grows within it, or is far larger than the others', is refused
as not nominal (:func:`not_nominal` states the two rules). The logs are split:
every ``1 / holdout``-th (sorted by path) is held out, and
the achieved false-warning rates are reported on both parts with their 95 %
upper bounds. Written to ``--out``: ``params.yaml`` (loads in the node and the
replay as it is), ``calibration.json`` (every figure), ``calibration.html`` and
``calibration.png`` (the nominal distributions with the chosen thresholds).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from . import calibrate_report as report
from .calibrate_logs import Nominal, component_of, not_nominal, read_nominal
from .config import EstimatorConfig, MonitorConfig
from .config.files import config_to_yaml
from .config.params import shown
from .config.phases import floor_text, name_problem
from .config.weights import weigh
from .core.phases import settle_mask
from .errors import ExitCode, FalmError, InputError, escaped, short
from .estimator import estimate_batch
from .estimator.alarm import rises
from .io.results.outputs import RunOutput, write_text_atomic
from .measure import nominal
from .options import HelpFormatter, add_config_arguments, config_of

SIGMAS = nominal.SIGMAS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = HelpFormatter
    p.add_argument("logs", nargs="+", metavar="LOG", type=Path,
                   help="nominal logs (no fault): rosbag2, ROS 1 .bag, PX4 .ulg")
    add_config_arguments(p)
    p.add_argument("--out", type=Path, default=Path("falm-calibration"),
                   help="output folder: params.yaml, calibration.json/.html/.png")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier calibration")
    p.add_argument("--false-warnings", type=float, default=0.05, metavar="PER_HOUR",
                   help="false-warning rate to choose warning_sigma for, per hour of nominal "
                        "data")
    p.add_argument("--false-alarms", type=float, default=0.01, metavar="PER_HOUR",
                   help="false-alarm rate of the divergence limit alone, per hour of nominal "
                        "data (the limit goes above what the logs hold for hold_s)")
    p.add_argument("--holdout", type=float, default=0.3, metavar="FRACTION",
                   help="share of the logs held out to check the chosen settings (0: none)")
    p.add_argument("--whiten", action="store_true",
                   help="propose a full weight matrix W = S^(-1/2) of the nominal error's "
                        "covariance S (shrunk toward its diagonal when the logs are short): "
                        "||dX|| is then the whitened error, its square chi-square")
    p.add_argument("--phase-floors", action="store_true",
                   help="an amplitude floor per guidance phase of phase_topic (std_msgs/String"
                        "), each from its own samples; the settling after a change is left "
                        "out of them and gets a divergence limit of its own "
                        "(phase_settle_limit)")
    p.add_argument("--quiet", action="store_true", help="no table on stdout")


def measure_logs(logs: list[Nominal]) -> dict:
    """Measure per component the scale (RMS per element) and correlation time."""
    comps = list(logs[0].config.components)
    of = np.array(component_of(logs[0].labels))
    out = {}
    for c in comps:
        cols = of == c
        per_log = [float(np.sqrt(np.mean(nominal.rms(n.dx[:, cols]) ** 2))) for n in logs]
        taus = [nominal.correlation_time(n.t, n.dx[:, cols]) for n in logs]
        pooled = float(np.sqrt(np.mean(np.concatenate([n.dx[:, cols] for n in logs]) ** 2)))
        ft = [x for x in taus if math.isfinite(x)]
        out[c] = {"scale": pooled, "scale_per_log": per_log,
                  "scale_sem": float(np.std(per_log, ddof=1) / math.sqrt(len(per_log)))
                  if len(per_log) > 1 else math.nan,
                  "corr_s": float(np.median(ft)) if ft else math.nan, "corr_s_per_log": taus}
    return out


def covariance(logs: list[Nominal], stats: dict) -> dict:
    """Return the nominal error's covariance (compared elements), shrunk, and W = S^(-1/2).

    Independent samples: the logs' duration over twice the longest correlation time.
    """
    taus = [s["corr_s"] for s in stats.values() if math.isfinite(s["corr_s"])]
    return nominal.whitening_of(np.concatenate([n.dx for n in logs]),
                                sum(float(n.t[-1] - n.t[0]) for n in logs),
                                max(taus, default=0.0))


def propose(logs: list[Nominal], stats: dict, config: MonitorConfig,
            user_weights: list[float] | None, cov: dict | None = None
            ) -> tuple[MonitorConfig, dict]:
    """Return the proposed configuration and the figures behind it (no warning_sigma yet).

    ``user_weights``: the weights the command line gave (``--tolerance``), kept;
    ``cov``: :func:`covariance` to weigh by its full matrix W instead (``--whiten``).
    """
    comps = list(config.components)
    tolerances = user_weights is not None
    weights = ([float(w) for w in user_weights] if tolerances
               else [1.0 / stats[c]["scale"] if stats[c]["scale"] > 0 else 1.0 for c in comps])
    if cov is not None:
        weights = [float(f"{v:.6g}") for v in np.asarray(cov["W"]).ravel()]
    wcfg = MonitorConfig.from_flat({**config.to_flat(), "weights": weights})
    norms = np.concatenate([np.linalg.norm(weigh(wcfg, n.dx), axis=1) for n in logs])
    lv = nominal.proposed_levels(norms)
    p999, p50, floor = lv["norm_p999"], lv["norm_p50"], lv["amplitude_floor"]
    notes = []
    if tolerances:
        if p999 < 1.0:
            floor = 1.0
        else:
            notes.append(f"the nominal error exceeds the tolerances 0.1 % of the time "
                         f"(99.9th percentile of ||dX|| {p999:.3g}): floor set above it")
    taus = [stats[c]["corr_s"] for c in comps if math.isfinite(stats[c]["corr_s"])]
    window = min(max(4.0 * max(taus), 5.0), 120.0) if taus else 10.0
    window = math.ceil(window * 2.0) / 2.0
    flat = {**config.to_flat(), "weights": weights, "amplitude_floor": _nice(floor),
            "warning_floor": _nice(max(floor / 4.0, lv["norm_p50"])), "window_s": window,
            "noise_corr_s": 0.0}
    return MonitorConfig.from_flat(flat), {"norm_p999": p999, "norm_p50": p50, "notes": notes}


def propose_phase_floors(cal: list[Nominal], cfg: MonitorConfig) -> tuple[MonitorConfig, dict]:
    """Return ``cfg`` with an amplitude floor per guidance phase, and the figures behind it.

    Each phase's floor by :func:`~falm_monitor.measure.nominal.proposed_levels` on its
    own samples at the proposed weights, the settling after each change left out
    (``phase_settle_divergence`` true: :func:`limit` gives the settling a limit of its
    own). A phase with too few samples keeps ``amplitude_floor`` (said in the notes).
    """
    est = cfg.estimator
    floors, levels = nominal.proposed_phase_floors(
        np.concatenate([np.linalg.norm(weigh(cfg, n.dx), axis=1) for n in cal]),
        np.concatenate([n.names for n in cal]),
        np.concatenate([settle_mask(n.t, n.changes, est.phase_settle_s) for n in cal]))
    if not floors:
        raise InputError(f"--phase-floors: no guidance phase has {nominal.MIN_PHASE_SAMPLES} "
                         "samples in the calibration logs (is the phase topic published?)")
    # a name phase_floors cannot hold (a newline, ESC, '=', a blank at an end: log text,
    # never written as configuration) keeps amplitude_floor
    unnamed = {k: why for k in floors if (why := name_problem(k)) is not None}
    floors = {k: v for k, v in floors.items() if k not in unnamed}
    if not floors:
        raise InputError(f"--phase-floors: no guidance phase has {nominal.MIN_PHASE_SAMPLES} "
                         "samples in the calibration logs under a name phase_floors can hold "
                         "(printable, no '=' or ',')")
    notes = [f"phase {shown(k)}: {why}, which phase_floors cannot hold: amplitude_floor "
             "applies to it" for k, why in unnamed.items()]
    notes += [f"phase {shown(k)}: {v['samples']} samples outside its settling, fewer than "
              f"{nominal.MIN_PHASE_SAMPLES}: amplitude_floor applies to it"
              for k, v in levels.items() if k not in floors and k not in unnamed]
    cfg = MonitorConfig.from_flat({**cfg.to_flat(), "phase_type": "std_msgs/msg/String",
                                   "phase_floors": floor_text(floors),
                                   "phase_settle_divergence": True})
    return cfg, {"phases": levels, "notes": notes}


def in_floor_units(n: Nominal, cfg: MonitorConfig, norm: np.ndarray) -> np.ndarray:
    """``||dX||`` over the floor in force at each sample, -inf while a phase change settles."""
    est = cfg.estimator
    floors = nominal.row_floors(n.names, est.floors_by_phase, est.amplitude_floor)
    return nominal.in_floors(norm, floors, settle_mask(n.t, n.changes, est.phase_settle_s))


def whitened_figures(cov: dict, cfg: MonitorConfig, cal: list[Nominal], held: list[Nominal],
                     stats: dict) -> dict:
    """Return the covariance, its shrinkage, and how chi-square the whitened ||dX||^2 is.

    Samples a correlation time apart (every other one is not independent): the
    Kolmogorov-Smirnov p-value of ||W dx||^2 against chi-square(n) on the calibration
    and the held-out logs.
    """
    n = cov["S"].shape[0]
    tau = max((s["corr_s"] for s in stats.values() if math.isfinite(s["corr_s"])),
              default=0.0)

    def fit(logs: list[Nominal]) -> float:
        z2 = []
        for lg in logs:
            step = max(1, int(round(2.0 * tau / max(float(np.median(np.diff(lg.t))), 1e-9))))
            z2.append((weigh(cfg, lg.dx[::step]) ** 2).sum(axis=1))
        return nominal.chi2_fit(np.concatenate(z2), n) if z2 else math.nan

    return {"S": cov["S"].tolist(), "shrinkage": cov["shrinkage"], "n_eff": cov["n_eff"],
            "labels": cal[0].labels, "chi2_p": {"calibration": fit(cal),
                                                "held_out": fit(held) if held else None}}


def _nice(x: float) -> float:
    """Round to three significant digits (a parameter file a person reads)."""
    return float(f"{x:.3g}")


#: parameters that change only what the alarm machines make of the indicators
_LEVELS_ONLY = frozenset({"warning_sigma", "divergence_factor", "amplitude_limit",
                          "phase_settle_divergence", "phase_floors", "phase_settle_limit"})


def z_series(n: Nominal, cfg: MonitorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return alpha / alpha_se, where the warning could fire, and ||dX|| (proposed config).

    None of them depends on the alarm's levels (warning_sigma, the divergence limit):
    computed once per log and configuration of the rest.
    """
    key = repr(sorted((k, v) for k, v in cfg.to_flat().items() if k not in _LEVELS_ONLY))
    if key not in n.z_cache:
        n.z_cache[key] = _z_series(n, cfg)
    return n.z_cache[key]


def _z_series(n: Nominal, cfg: MonitorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    est: EstimatorConfig = cfg.estimator
    res = estimate_batch(n.t, weigh(cfg, n.dx), est)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = res["alpha"] / res["alpha_se"]
    norm = np.exp(res["log_norm"])
    eligible = res["valid"] & (norm > est.warning_floor)
    return z, eligible, norm


def choose_sigma(cal: list[Nominal], cfg: MonitorConfig, rate: float) -> tuple[float, dict]:
    hours = sum(n.hours for n in cal)
    counts = np.zeros(len(SIGMAS), dtype=int)
    for n in cal:
        z, el, _ = z_series(n, cfg)
        counts += nominal.warning_counts(n.t, z, el, SIGMAS, cfg.estimator.hold_s,
                                         cfg.estimator.warning_clear_s)
    sigma = nominal.choose_sigma(counts, rate * hours)
    if sigma != sigma:
        raise InputError(f"no warning_sigma up to {SIGMAS[-1]:g} gives {rate:g} false warnings "
                         "per hour on these logs: are they nominal?")
    return sigma, {"sigma_met": sigma - nominal.MARGIN,
                   "counts": dict(zip(SIGMAS.tolist(), counts.tolist()))}


def limit(cal: list[Nominal], cfg: MonitorConfig, rate: float, tolerances: bool
          ) -> MonitorConfig:
    """Return ``cfg`` with the divergence limit for ``rate`` false alarms per hour.

    ``divergence_factor`` by :func:`~falm_monitor.measure.nominal.choose_limit` on the
    calibration logs' ``||dX||``; with tolerances, never below the configured factor
    (the tolerance says what is acceptable; the data only raise it).
    """
    est = cfg.estimator
    by_phase = bool(est.phase_floors)
    allowed = rate * sum(n.hours for n in cal)
    at_least = est.divergence_factor if tolerances else 0.0
    settle = 0.0
    if by_phase:  # in units of each sample's floor, the settling left out with its own limit
        factor, settle = nominal.limits_by_phase(
            [(n.t, z_series(n, cfg)[2], n.names, settle_mask(n.t, n.changes, est.phase_settle_s))
             for n in cal], est.floors_by_phase, est.amplitude_floor, est.hold_s, est.clear_s,
            allowed, at_least)
    else:
        counts = nominal.limit_counts([(n.t, z_series(n, cfg)[2]) for n in cal],
                                      est.amplitude_floor, est.hold_s, est.clear_s)
        factor = nominal.choose_limit(counts, allowed)
        factor = _nice(max(factor, at_least)) if factor == factor else factor
    if factor != factor:
        raise InputError(f"the nominal error stays above {nominal.LIMIT_FACTORS[-1]:g} "
                         "amplitude floors for hold_s on these logs: are they nominal?")
    # counted through the phase changes the logs hold: the limit lies above their nominal
    # transients, so the settling need not silence it (by phase: it was left out, and the
    # settling has a limit of its own, counted on it with what is left of the budget)
    return MonitorConfig.from_flat({**cfg.to_flat(), "divergence_factor": factor,
                                    "amplitude_limit": 0.0, "phase_settle_divergence": by_phase,
                                    "phase_settle_limit": settle})


def _beyond_limit(n: Nominal, cfg: MonitorConfig, norm: np.ndarray) -> np.ndarray:
    """Where ``||dX||`` is beyond the divergence limit in force (by phase: the settling's own)."""
    est = cfg.estimator
    if not est.phase_floors:
        return norm > math.exp(est.log_limit)
    settling = settle_mask(n.t, n.changes, est.phase_settle_s)
    limit = est.phase_settle_limit if est.phase_settle_limit > 0 else math.inf
    return (in_floor_units(n, cfg, norm) > est.divergence_factor) | (settling & (norm > limit))


def rate_at(logs: list[Nominal], cfg: MonitorConfig) -> dict:
    hours = sum(n.hours for n in logs)
    est = cfg.estimator
    k = a = 0
    for n in logs:
        z, el, norm = z_series(n, cfg)
        k += int(nominal.warning_counts(n.t, z, el, [est.warning_sigma], est.hold_s,
                                        est.warning_clear_s)[0])
        a += len(rises(n.t, _beyond_limit(n, cfg, norm), est.hold_s, est.clear_s))
    return {"logs": len(logs), "hours": hours, "false_warnings": k,
            "per_hour": k / hours if hours > 0 else math.nan,
            "per_hour_95_upper": nominal.poisson_upper(k, hours), "limit_alarms": a}


def split(logs: list[Path], holdout: float) -> tuple[list[int], list[int]]:
    """Return the calibration and held-out logs' indices.

    Every ``1/holdout``-th log (sorted by path) is held out; at least one of two or more.
    """
    order = sorted(range(len(logs)), key=lambda i: str(logs[i]))
    if not holdout > 0.0 or len(logs) < 2:
        return order, []
    every = max(int(round(1.0 / holdout)), 2)
    held = [i for k, i in enumerate(order) if k % every == every - 1] or [order[-1]]
    return [i for i in order if i not in held], held


def run(args: argparse.Namespace) -> int:
    if not 0.0 <= args.holdout < 1.0:
        raise FalmError(f"--holdout {args.holdout:g}: give a share in [0, 1), e.g. 0.3")
    if not 0.0 < args.false_warnings < math.inf:
        raise FalmError(f"--false-warnings {args.false_warnings:g}: give a finite rate > 0 per "
                        "hour")
    if not 0.0 < args.false_alarms < math.inf:
        raise FalmError(f"--false-alarms {args.false_alarms:g}: give a finite rate > 0 per hour")
    config, explicit = config_of(args)
    # the output first: a failure anywhere below leaves --out marked failed, never an
    # older calibration's params.yaml looking current
    with RunOutput(args.out, args.overwrite) as out:
        tolerances = "weights" in explicit
        seen: dict[Path, Path] = {}
        for log in args.logs:  # one log given twice would be held out against itself
            key = log.resolve()
            if key in seen:
                raise FalmError(f"{short(str(log), 56)} is the same log as "
                                f"{short(str(seen[key]), 56)}: give each nominal log once")
            seen[key] = log
        logs = [read_nominal(log, config, explicit, args.phase_floors) for log in args.logs]
        kinds = {(n.config.state_type, n.config.reference_type, tuple(n.labels)) for n in logs}
        if len(kinds) > 1:
            raise InputError("the logs differ in message types or dX elements: calibrate one "
                             "vehicle's logs together (same topics and types)")
        why = not_nominal(logs)
        if why:
            raise InputError(why)
        cal_i, held_i = split(args.logs, args.holdout)
        cal, held = [logs[i] for i in cal_i], [logs[i] for i in held_i]
        stats = measure_logs(cal)
        flat = [c for c, s in stats.items() if not s["scale"] > 0.0]
        if flat and not tolerances:
            raise InputError(f"component {', '.join(flat)}: the nominal error is 0 on every "
                             "sample (state and reference carry the same values?): leave it out "
                             "of --components, or give --tolerance")
        cov = covariance(cal, stats) if args.whiten else None
        if cov is not None and tolerances:
            raise InputError("--whiten proposes the weights (a full matrix): drop --tolerance, "
                             "or calibrate without --whiten")
        cfg, fig = propose(cal, stats, logs[0].config,
                           list(config.weights) if tolerances else None, cov)
        phases = None
        if args.phase_floors:
            cfg, phases = propose_phase_floors(cal, cfg)
            fig["notes"] += phases["notes"]
        cfg = limit(cal, cfg, args.false_alarms, tolerances)
        sigma, sig = choose_sigma(cal, cfg, args.false_warnings)
        cfg = MonitorConfig.from_flat({**cfg.to_flat(), "warning_sigma": sigma})
        result = {
            "logs": {"calibration": [str(n.log) for n in cal],
                     "held_out": [str(n.log) for n in held]},
            "samples": sum(len(n.t) for n in logs), "hours": sum(n.hours for n in logs),
            "components": stats, "figures": fig, "sigma": sig,
            "target_false_warnings_per_hour": args.false_warnings,
            "target_false_alarms_per_hour": args.false_alarms,
            "achieved": {"calibration": rate_at(cal, cfg),
                         "held_out": rate_at(held, cfg) if held else None},
            "proposed": {k: cfg.to_flat()[k] for k in (
                "weights", "amplitude_floor", "divergence_factor", "phase_settle_divergence",
                "phase_floors", "phase_settle_limit", "warning_floor", "window_s",
                "noise_corr_s", "warning_sigma")},
            "notes": [f"{n.log}: {x}" for n in logs for x in n.notes] + fig["notes"],
        }
        if cov is not None:
            result["covariance"] = whitened_figures(cov, cfg, cal, held, stats)
        if phases is not None:
            result["phases"] = phases["phases"]
        # a comment line each: escaped, so no text of a log can end a comment and begin YAML
        header = "".join(f"# {escaped(line)}\n" for line in report.summary_lines(result))
        write_text_atomic(out.path / "params.yaml", header + config_to_yaml(cfg))
        write_text_atomic(out.path / "calibration.json",
                          json.dumps(result, indent=2, sort_keys=True, default=_num) + "\n")
        report.write_page(out.path, result, [(*z_series(n, cfg), n.dx) for n in cal], cfg,
                          component_of(cal[0].labels))
        out.commit()
    if not args.quiet:
        print("\n".join(escaped(x) for x in report.summary_lines(result)))
        print(f"  outputs: {args.out}/ (params.yaml loads in the node and in falm replay "
              "--config)")
    for note in result["notes"]:
        print(f"falm: note: {note}", file=sys.stderr)
    return ExitCode.OK


def _num(x):
    return None if isinstance(x, float) and not math.isfinite(x) else str(x)
