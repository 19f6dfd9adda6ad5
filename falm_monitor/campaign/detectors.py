"""Detectors the detection campaign compares, behind one interface.

A detector maps one run's telemetry (:class:`RunData`: what the monitor's
pipeline made of the state and reference topics) and a threshold to the times
its alarm rises (:meth:`Detector.alarms`). All of them see the same samples.

* ``falm`` (:class:`Falm`): the shipped estimator and alarm, ``alpha_threshold``
  swept; the estimator itself runs (:func:`falm_monitor.core.pipeline_batch.estimate`),
  with its divergence limit, floor, hysteresis and phase handling. ``falm_growth``
  is the same with the divergence limit off: the growth test alone;
  ``falm_limit`` the shipped growth test with the divergence limit swept (a
  combined growth and amplitude detector).
  ``falm_warning``: the early-warning level (level >= 1), ``warning_sigma`` swept.
* ``norm`` (:class:`NormThreshold`): ``||dX||`` above a threshold, the tolerance
  monitor every stack has.
* ``cusum`` (:class:`Cusum`): Page's CUSUM on the log-norm increments ``Y_k =
  l_k - l_{k-1}`` with drift allowance ``nu`` [1/s]: ``S_k = max(0, S_{k-1} + Y_k
  - nu dt_k)``, the log-growth beyond ``nu`` since the last time there was none.
* ``nis`` (:class:`Nis`): the chi-square statistic ``dX^T S^-1 dX`` with ``S``
  the covariance of dX on nominal training runs.
* ``mu_jacobian`` (:class:`JacobianMu`): the paper's baseline, the logarithmic
  norm ``mu_2(W J W^-1)`` of the closed-loop model's Jacobian, linearised at the
  navigation state along the reference with the *nominal* model (engine lag,
  gains by phase, throttle limits, the mass known on board): what a model-based
  monitor that does not know the fault computes.
* ``alpha_inst`` (:class:`InstantAlpha`): the finite difference of the log norm,
  no window (the paper's alpha(t) item).

Statistic detectors raise when the statistic exceeds the threshold on every
sample for ``hold_s`` and clear when it has been at or below it for ``clear_s``:
the estimator's own state machine (:func:`~falm_monitor.estimator.alarm.machine_batch`)
with the configuration's hold and clear times, so that the comparison is about
the statistics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..config import MonitorConfig
from ..core.pipeline import MonitorPipeline
from ..core.pipeline_batch import Perturbations, estimate
from ..estimator import BatchResult, Transition
from ..estimator.alarm import rises


@dataclass
class RunData:
    """One run as the monitor saw it, and the model a model-based monitor knows.

    ``p`` are the pipeline's perturbations (stamps, weighted dX, reference speed,
    arrival numbers), ``phase`` the phase messages (arrival number, payload),
    ``result`` the shipped estimator's output over them. ``model`` holds, per
    sample, what :class:`JacobianMu` linearises with (see
    :func:`falm_monitor.campaign.evaluate.model_arrays`); empty without one.
    """

    p: Perturbations
    phase: list
    result: BatchResult
    config: MonitorConfig
    model: dict[str, np.ndarray] = field(default_factory=dict)
    #: the same run through the configuration with calibrate's full weight matrix
    whitened: RunData | None = None
    #: and through the one with its floors by guidance phase too (--phase-floors)
    phased: RunData | None = None
    #: each statistic detector's series over this run, by detector name (computed once)
    stats: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return self.p.t


class Detector:
    """A detector: name, threshold grid, and alarm rise times for a threshold.

    Subclasses define :meth:`statistic` (per sample, on the run's samples) or
    override :meth:`alarms`. ``grid`` is the threshold sweep (fixed and
    documented, so runs compare); ``operating`` the shipped setting, if any.
    """

    name = ""
    label = ""
    unit = ""
    grid: np.ndarray = np.zeros(0)
    operating: float | None = None

    def marks(self) -> dict[str, float]:
        """Return the settings marked on the curves: the shipped one, and any other."""
        return {} if self.operating is None else {"shipped": float(self.operating)}

    def statistic(self, run: RunData) -> np.ndarray:
        raise NotImplementedError

    def alarms(self, run: RunData, threshold: float) -> np.ndarray:
        """Return the times the alarm rises at ``threshold`` (ascending)."""
        c = run.config.estimator
        return rises(run.t, self._stat(run) > threshold, c.hold_s, c.clear_s)

    def _stat(self, run: RunData) -> np.ndarray:
        if self.name not in run.stats:
            run.stats[self.name] = np.nan_to_num(self.statistic(run), nan=-np.inf)
        return run.stats[self.name]


def _falm_rises(run: RunData, config: MonitorConfig, kind: Transition) -> np.ndarray:
    pipe = MonitorPipeline(config)
    res = estimate(pipe.state, pipe.params, run.p, run.phase)
    if res is None:
        return np.zeros(0)
    return np.array([e.t for e in res.events if e.kind == kind])


class Falm(Detector):
    """The shipped alarm, ``alpha_threshold`` swept (the estimator runs for each)."""

    name, label, unit = "falm", "FALM alarm (shipped)", "alpha_threshold [1/s]"
    grid = np.geomspace(0.005, 2.0, 28)
    divergence = True

    def __init__(self, operating: float | None = None) -> None:
        self.operating = operating
        if operating is not None:  # the shipped setting is one of the sweep's points
            self.grid = np.unique(np.append(type(self).grid, float(operating)))

    def config(self, run: RunData, threshold: float) -> MonitorConfig:
        extra = {} if self.divergence else {"divergence_factor": 0.0, "amplitude_limit": 0.0}
        return run.config.with_values(alpha_threshold=float(threshold), **extra)

    def alarms(self, run: RunData, threshold: float) -> np.ndarray:
        if self.divergence and self.operating is not None and threshold == self.operating \
                and run.config.estimator.alpha_threshold == threshold:
            return np.array([e.t for e in run.result.events if e.kind == Transition.RAISED])
        return _falm_rises(run, self.config(run, threshold), Transition.RAISED)


class FalmWhitened(Falm):
    """The alarm with ``falm calibrate --whiten``'s W = S^(-1/2) and levels.

    W and the levels from the campaign's nominal-flight calibration stream;
    ``alpha_threshold`` swept.

    Its divergence limit is then a chi-square test on the whitened error; the growth
    test and the warning come on top.
    """

    name, label = "falm_white", "FALM alarm, W = S^-1/2 (calibrated)"
    which = "whitened"  # the RunData field of the configuration

    def alarms(self, run: RunData, threshold: float) -> np.ndarray:
        w = getattr(run, self.which)
        if w is None:
            return np.zeros(0)
        if threshold == w.config.estimator.alpha_threshold:
            return np.array([e.t for e in w.result.events if e.kind == Transition.RAISED])
        return _falm_rises(w, w.config.with_values(alpha_threshold=float(threshold)),
                           Transition.RAISED)


class FalmPhased(FalmWhitened):
    """The whitened alarm with calibrate's amplitude floors by guidance phase."""

    name, label = "falm_phase", "FALM alarm, whitened, floors by phase"
    which = "phased"


class FalmWhitenedWarning(Detector):
    """The whitened configuration's level >= 1 at its calibrated warning_sigma (one point)."""

    name, label, unit = "falm_white_warning", "FALM warning, W = S^-1/2 (calibrated)", \
        "warning_sigma"

    def __init__(self, operating: float | None = None) -> None:
        self.operating = operating
        self.grid = np.array([operating]) if operating is not None else np.zeros(0)

    def alarms(self, run: RunData, threshold: float) -> np.ndarray:
        w = run.whitened
        if w is None:
            return np.zeros(0)
        res = w.result
        level, t = res["level"][res["accepted"]], res["t"][res["accepted"]]
        up = np.flatnonzero(np.diff(np.concatenate([[0.0], level >= 1]).astype(np.int8)) > 0)
        return t[up]


class FalmGrowth(Falm):
    """The shipped alarm without its divergence limit: the growth test alone."""

    name, label = "falm_growth", "FALM growth test only"
    divergence = False


class FalmLimit(Falm):
    """The shipped alarm with its divergence limit swept (``amplitude_limit``, dX units).

    The growth test combined with an amplitude test.
    """

    name, label, unit = "falm_limit", "FALM, divergence limit swept", "amplitude_limit"

    def __init__(self, operating: float | None = None, floor: float = 1.0) -> None:
        # the limit must lie beyond the floor (the configuration refuses less)
        self.grid = floor * np.geomspace(1.05, 30.0, 30)
        self.operating = operating
        if operating is not None:
            self.grid = np.unique(np.append(self.grid, float(operating)))

    def config(self, run: RunData, threshold: float) -> MonitorConfig:
        return run.config.with_values(amplitude_limit=float(threshold))

    def alarms(self, run: RunData, threshold: float) -> np.ndarray:
        return _falm_rises(run, self.config(run, threshold), Transition.RAISED)


class FalmWarning(Detector):
    """The early warning (level >= 1: warning or alarm), ``warning_sigma`` swept."""

    name, label, unit = "falm_warning", "FALM warning level", "warning_sigma"
    grid = np.geomspace(0.5, 200.0, 24)

    def __init__(self, operating: float | None = None, calibrated: float | None = None) -> None:
        self.operating = operating
        self.calibrated = calibrated  # from the nominal training runs (evaluate.calibrate)
        extra = [float(x) for x in (operating, calibrated) if x is not None]
        if extra:
            self.grid = np.unique(np.append(type(self).grid, extra))

    def marks(self) -> dict[str, float]:
        out = super().marks()
        if self.calibrated is not None:
            out["calibrated"] = self.calibrated
        return out

    def alarms(self, run: RunData, threshold: float) -> np.ndarray:
        cfg = run.config.with_values(warning_sigma=float(threshold))
        pipe = MonitorPipeline(cfg)
        res = estimate(pipe.state, pipe.params, run.p, run.phase)
        if res is None:
            return np.zeros(0)
        level = res["level"][res["accepted"]]
        t = res["t"][res["accepted"]]
        up = np.flatnonzero(np.diff(np.concatenate([[0.0], level >= 1]).astype(np.int8)) > 0)
        return t[up]


class NormThreshold(Detector):
    name, label, unit = "norm", "||dX|| threshold", "||dX||"
    grid = np.geomspace(0.05, 30.0, 36)

    def statistic(self, run: RunData) -> np.ndarray:
        return np.linalg.norm(run.p.dx, axis=1)


class Cusum(Detector):
    """Page's CUSUM on the log-norm increments, drift allowance ``nu`` [1/s].

    ``S_k = max(0, S_{k-1} + Y_k - nu dt_k)`` over the run, ``S_0 = 0``; in
    closed form ``C_k - min(0, min_{j<=k} C_j)`` with ``C`` the cumulative sum of
    ``Y - nu dt`` (exact, vectorised). Steps across a reset of the estimator's
    window (a gap, a phase change) count as 0.
    """

    name, label, unit = "cusum", "CUSUM on ln||dX|| increments", "h [ln units]"
    grid = np.geomspace(0.05, 30.0, 36)

    def __init__(self, nu: float = 0.025) -> None:
        self.nu = float(nu)

    def statistic(self, run: RunData) -> np.ndarray:
        res = run.result
        acc = res["accepted"]
        return cusum(res["t"][acc], res["log_norm"][acc], self.nu,
                     ~np.isfinite(res["alpha_inst"][acc]))


def cusum(t: np.ndarray, log_norm: np.ndarray, nu: float, reset: np.ndarray | None = None
          ) -> np.ndarray:
    """CUSUM ``S`` of the increments of ``log_norm`` beyond ``nu`` per second.

    See :class:`Cusum`. ``reset`` (N,) marks rows whose increment does not count
    (the first after a gap or a window restart). Shapes: ``t``, ``log_norm``
    (N,); returns (N,).
    """
    if not len(t):
        return np.zeros(0)
    y = np.diff(log_norm, prepend=log_norm[0]) - nu * np.diff(t, prepend=t[0])
    if reset is not None:
        y[reset] = 0.0
    y[~np.isfinite(y)] = 0.0
    c = np.cumsum(y)
    return c - np.minimum(np.minimum.accumulate(c), 0.0)


class Nis(Detector):
    """Chi-square statistic of dX against the nominal covariance (trained)."""

    name, label, unit = "nis", "chi-square (NIS) on dX", "dX^T S^-1 dX"
    grid = np.geomspace(0.3, 1e5, 40)

    def __init__(self, covariance: np.ndarray | None = None) -> None:
        self.inv = None if covariance is None else np.linalg.inv(covariance)

    @staticmethod
    def fit(dx: np.ndarray) -> np.ndarray:
        """Return the covariance of nominal dX rows (mean included: a bias is nominal)."""
        return np.cov(np.asarray(dx, dtype=float), rowvar=False, bias=False)

    def statistic(self, run: RunData) -> np.ndarray:
        if self.inv is None:
            raise ValueError("Nis needs a covariance: Nis(Nis.fit(nominal_dx))")
        dx = run.p.dx
        return np.einsum("ij,jk,ik->i", dx, self.inv, dx)


class JacobianMu(Detector):
    """mu_2 of the weighted closed-loop Jacobian of the nominal model (module docstring)."""

    name, label, unit = "mu_jacobian", "Jacobian log-norm mu_2(J) (paper)", "mu [1/s]"
    grid = np.concatenate([np.linspace(-1.0, 5.0, 13), np.geomspace(5.5, 200.0, 27)])

    def statistic(self, run: RunData) -> np.ndarray:
        m = run.model
        if not m:
            raise ValueError("JacobianMu needs the run's model arrays")
        return jacobian_mu(**m)


def jacobian_mu(u, w, tau, zeta, f_min, f_max, weights) -> np.ndarray:
    """Return ``mu_2(W J W^-1)`` per sample of the 9-state closed loop.

    States: position, velocity and thrust-acceleration errors (engine lag
    ``tau``); ``J = [[0, I, 0], [0, 0, I], [-w^2 D / tau, -2 zeta w D / tau, -I / tau]]``
    with ``D = dL/du`` the throttle limiter's Jacobian at the commanded force
    ``u`` (N, 3): identity inside the limits; ``(f/|u|)(I - u u^T/|u|^2)`` when
    clipped to ``f`` (a saturated engine only turns; D is scale-free, so the
    mass only enters through ``u = m a_cmd``). ``w`` (N,) per sample; ``tau``,
    ``zeta``, the force limits ``f_min``/``f_max`` scalars; ``weights`` (9,) the
    norm's weighting.

    Shapes: all per-sample arrays (N,) or (N, 3); returns (N,).
    """
    N = len(u)
    un = np.linalg.norm(u, axis=1)
    lim = np.clip(un, f_min, f_max)
    inside = (un >= f_min) & (un <= f_max)
    with np.errstate(invalid="ignore", divide="ignore"):
        uh = np.where(un[:, None] > 0, u / np.where(un > 0, un, 1.0)[:, None], 0.0)
        scale = np.where(un > 0, lim / np.where(un > 0, un, 1.0), 1.0)
    eye = np.broadcast_to(np.eye(3), (N, 3, 3))
    proj = eye - uh[:, :, None] * uh[:, None, :]
    D = np.where(inside[:, None, None], eye, scale[:, None, None] * proj)
    J = np.zeros((N, 9, 9))
    J[:, 0:3, 3:6] = np.eye(3)
    J[:, 3:6, 6:9] = np.eye(3)
    J[:, 6:9, 0:3] = -(w * w / tau)[:, None, None] * D
    J[:, 6:9, 3:6] = -(2.0 * zeta * w / tau)[:, None, None] * D
    J[:, 6:9, 6:9] = -(1.0 / tau) * np.eye(3)
    wv = np.asarray(weights, dtype=float)
    Jw = J * wv[None, :, None] / wv[None, None, :]
    sym = 0.5 * (Jw + np.transpose(Jw, (0, 2, 1)))
    return np.linalg.eigvalsh(sym)[:, -1]


class InstantAlpha(Detector):
    name, label, unit = "alpha_inst", "instantaneous alpha (finite difference)", "1/s"
    grid = np.geomspace(0.01, 20.0, 36)

    def statistic(self, run: RunData) -> np.ndarray:
        res = run.result
        return res["alpha_inst"][res["accepted"]]


def default_detectors(config: MonitorConfig, nominal_cov: np.ndarray,
                      warning_sigma: float | None = None,
                      whitened: MonitorConfig | None = None,
                      phased: MonitorConfig | None = None) -> list[Detector]:
    """Return the campaign's detectors, FALM's operating points from ``config``.

    ``warning_sigma``: the warning's level calibrated on the nominal training runs,
    marked beside the shipped one; ``whitened``: the configuration with calibrate's
    full weight matrix, whose alarm and warning are compared too; ``phased``: that
    one with its floors by guidance phase, whose alarm is compared too.
    """
    c = config.estimator
    limit = c.amplitude_limit or c.divergence_factor * c.amplitude_floor
    white: list[Detector] = [] if whitened is None else [
        FalmWhitened(whitened.estimator.alpha_threshold),
        FalmWhitenedWarning(whitened.estimator.warning_sigma)]
    if phased is not None:
        white.insert(1, FalmPhased(phased.estimator.alpha_threshold))
    return [Falm(c.alpha_threshold), *white, FalmGrowth(c.alpha_threshold),
            FalmLimit(limit if limit > c.amplitude_floor else None, c.amplitude_floor),
            FalmWarning(c.warning_sigma, warning_sigma), NormThreshold(),
            Cusum(nu=0.5 * c.alpha_threshold),
            Nis(nominal_cov), JacobianMu(), InstantAlpha()]


__all__ = ["Cusum", "Detector", "Falm", "FalmGrowth", "FalmLimit", "FalmPhased", "FalmWarning",
           "FalmWhitened",
           "FalmWhitenedWarning", "InstantAlpha",
           "JacobianMu", "Nis", "NormThreshold", "RunData", "cusum", "default_detectors",
           "jacobian_mu", "rises"]
