"""The campaign's runs: the fault model's draws, and labels from the simulated truth.

Fixed before any detector was looked at, and documented here:

* Every run is dispersed as the simulator documents: delivery state at
  powered-descent initiation, IMU bias and noise, altimeter and velocimeter
  noise, and thrust: a per-run bias drawn from N(0, 1 %) (the engine's
  calibration; the demo's "biased" descent is a 3-sigma -3 %) and 0.5 % white
  noise.
* A run is nominal with probability 0.25, carries the benign transient with
  0.15, and one of six harmful kinds with 0.10 each (:data:`DEFAULT_DRAWS`).
  Every run has its own seed (a spawn of the campaign's
  :class:`numpy.random.SeedSequence`), the simulator's dispersions (delivery
  state, thrust, IMU, altimeter, velocimeter) and its fault's onset and size.
* Onsets are uniform over 60-720 s (braking and terminal phases); magnitudes
  uniform over the ranges in :data:`DEFAULT_DRAWS`. Whether a fault leads to a
  failure is up to the physics.
* Labels (:func:`label_of`) come from the truth (:data:`falm_monitor.sim.LANDING`):
  failed unless ``landed``; ``t_fail`` the touchdown (the end of the simulation
  with no touchdown); ``t_fault`` the earliest onset of a harmful fault.

A user adds a kind by registering its physics (:func:`falm_monitor.sim.register_fault`)
and passing a :class:`FaultDraw` list to :func:`draw_scenarios`; the campaign
itself needs no change.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from ..sim import SUCCESS, T_END, Fault, Scenario, Telemetry, dispersed

ONSET = (60.0, 720.0)
THRUST_BIAS_SIGMA = 0.01  # per-run thrust calibration error, 1 sigma


@dataclass(frozen=True)
class FaultDraw:
    """How a share of the runs is faulted: ``make(rng, onset)`` returns the faults.

    ``harmful`` False marks a kind that must not lead to a failure (its alarms are
    false alarms); ``ranges`` documents the magnitudes drawn.
    """

    name: str
    share: float
    make: Callable[[np.random.Generator, float], tuple[Fault, ...]]
    harmful: bool = True
    ranges: str = ""


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


DEFAULT_DRAWS: tuple[FaultDraw, ...] = (
    FaultDraw("nominal", 0.25, lambda rng, on: (), harmful=False, ranges="no fault"),
    FaultDraw("benign_transient", 0.15,
              lambda rng, on: (Fault("benign_transient", on, _u(rng, 0.5, 1.0),
                                     _u(rng, 10.0, 30.0)),),
              harmful=False, ranges="engine lag 0.5-1.0 s and gain x1.25 for 10-30 s"),
    FaultDraw("engine_lag", 0.10,
              lambda rng, on: (Fault("engine_lag", on, _u(rng, 0.5, 3.0)),),
              ranges="engine lag 0.5-3.0 s from onset"),
    FaultDraw("lag_and_gain", 0.10,
              lambda rng, on: (Fault("engine_lag", on, _u(rng, 1.0, 2.0)),
                               Fault("gain_overcorrection", on, _u(rng, 2.0, 4.0))),
              ranges="the demo's mechanism: engine lag 1.0-2.0 s with gain x2-x4"),
    FaultDraw("thrust_loss", 0.10,
              lambda rng, on: (Fault("thrust_loss", on, _u(rng, 0.05, 0.5)),),
              ranges="thrust 5-50 % low from onset"),
    FaultDraw("accel_bias", 0.10,
              lambda rng, on: (Fault("accel_bias", on, _u(rng, 0.005, 0.05)),),
              ranges="accelerometer bias step 0.005-0.05 m/s^2 (x, z)"),
    FaultDraw("altimeter_dropout", 0.10,
              lambda rng, on: (Fault("altimeter_dropout", on, 0.0, _u(rng, 30.0, 400.0)),),
              ranges="altimeter and velocimeter out for 30-400 s"),
    FaultDraw("gain_overcorrection", 0.10,
              lambda rng, on: (Fault("gain_overcorrection", on, _u(rng, 1.5, 4.0)),),
              ranges="tracking gain x1.5-x4 from onset"),
)


@dataclass(frozen=True)
class Run:
    """One campaign run: its number, kind (the draw's name) and scenario."""

    index: int
    kind: str
    harmful: bool
    scenario: Scenario


def draw_scenarios(n: int, seed: int, draws: tuple[FaultDraw, ...] = DEFAULT_DRAWS,
                   base: Scenario = SUCCESS) -> list[Run]:
    """Draw ``n`` runs (reproducible by ``seed``, each from its own generator).

    Raises:
        ValueError: shares that are negative or do not sum to 1, or n < 1.
    """
    if n < 1:
        raise ValueError(f"the campaign needs at least one run (n = {n})")
    shares = np.array([d.share for d in draws], dtype=float)
    if (shares < 0).any() or not math.isclose(shares.sum(), 1.0, abs_tol=1e-9):
        raise ValueError(f"fault draw shares must be >= 0 and sum to 1 (they sum to "
                         f"{shares.sum():g})")
    runs = []
    for i, ss in enumerate(np.random.SeedSequence(seed).spawn(n)):
        rng = np.random.default_rng(ss)
        d = draws[int(rng.choice(len(draws), p=shares))]
        onset = _u(rng, *ONSET)
        faults = d.make(rng, onset)
        sim_seed = int(rng.integers(0, 2**31 - 1))
        bias = float(rng.normal(0.0, THRUST_BIAS_SIGMA))
        runs.append(Run(i, d.name, d.harmful and bool(faults),
                        dispersed(base, sim_seed, name=f"run{i:04d}", faults=faults,
                                  thrust_bias=bias)))
    return runs


def nominal_flight_scenarios(n: int, seed: int, draws: tuple[FaultDraw, ...] = DEFAULT_DRAWS
                             ) -> list[Scenario]:
    """Return runs of what must not alarm (the harmless draws, in their shares).

    What ``falm calibrate`` is given in the campaign: nominal flight, benign
    transients included, from seeds the scored runs never use (the campaign's seed
    mixed with a constant, as :func:`training_scenarios`).
    """
    harmless = tuple(d for d in draws if not d.harmful)
    total = sum(d.share for d in harmless)
    harmless = tuple(replace(d, share=d.share / total) for d in harmless)
    seq = int(np.random.SeedSequence([seed, 104729]).generate_state(1)[0])
    return [r.scenario for r in draw_scenarios(n, seq, harmless)]


def training_scenarios(n: int, seed: int, base: Scenario = SUCCESS) -> list[Scenario]:
    """Nominal runs, seeded apart from the campaign's, to fit the baselines on."""
    seq = np.random.SeedSequence([seed, 7919])
    out = []
    for i, ss in enumerate(seq.spawn(n)):
        rng = np.random.default_rng(ss)
        out.append(dispersed(base, int(rng.integers(0, 2**31 - 1)), name=f"train{i:03d}",
                             thrust_bias=float(rng.normal(0.0, THRUST_BIAS_SIGMA))))
    return out


@dataclass(frozen=True)
class Label:
    """The truth of a run: outcome, and the times detection is measured against."""

    outcome: str
    failed: bool
    t_fail: float | None  # touchdown of a failed run (the end without one)
    t_fault: float | None  # earliest onset of a harmful fault
    duration: float  # the flight: first to last sample [s]


def label_of(run: Run, tel: Telemetry) -> Label:
    """Label a run from its simulated truth (module docstring)."""
    failed = tel.outcome != "landed"
    t_fail = None
    if failed:
        t_fail = tel.touchdown_t if math.isfinite(tel.touchdown_t) else T_END
    t_fault = min((f.onset_s for f in run.scenario.faults), default=None) if run.harmful \
        else None
    dur = float(tel.t[-1] - tel.t[0]) if len(tel.t) else 0.0
    return Label(tel.outcome, failed, t_fail, t_fault, dur)
