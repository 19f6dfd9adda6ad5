"""The scalar and batch twins: each pair agrees by its stated contract, and none is left out.

A rule the node runs per message has a scalar form (Python floats: a numpy call on one
float costs about ten times the arithmetic) beside its batch form (the replay's arrays).
Where one body serves both at no cost, there is one body (``wrap_angle``). Each pair
left has a contract in ``parity.TWINS``: the same bits where both sides are IEEE-exact
operations, a stated number of ulps where numpy computes a transcendental function on
one side and libm on the other (numpy's SIMD kernel depends on the CPU: on AVX-512
``np.arctan2`` and ``math.atan2`` differ by an ulp on some inputs), the parity tolerance
where the algorithms differ. Each pair is compared through its contract, here or in its
stage's own property test, on inputs that hit its branches, NaN and infinities
included; the tests at the end find every pair in the package and fail on one without
a contract, one no test checks through it, or one doc/architecture.md states otherwise.
The twin tests also run once more with numpy's dispatch narrowed to its baseline.
"""

from __future__ import annotations

import ast
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from parity import TRANSCENDENTAL_ULPS, TWINS, Contract, Kind, contract, ulp_distance
from props import examples
from simd import narrowed_env, simd_report

from falm_monitor.adapters.fields import Fields
from falm_monitor.adapters.rotations import (
    quat_normalise,
    quat_normalise_batch,
    wrap_angle,
    yaw_batch,
)
from falm_monitor.adapters.rotations import yaw as yaw_of
from falm_monitor.config import EstimatorConfig
from falm_monitor.config.weights import matvec, matvec_batch
from falm_monitor.core import frames
from falm_monitor.estimator import noise
from falm_monitor.estimator.alarm import (
    level_batch,
    level_of,
    warning_evidence,
    warning_evidence_batch,
)
from falm_monitor.estimator.lognorm import log_norm_batch, log_norm_fn
from falm_monitor.estimator.state import Params

PKG = Path(__file__).resolve().parents[1] / "falm_monitor"
TESTS = Path(__file__).resolve().parent
DOC = PKG.parent / "doc" / "architecture.md"

#: floats that hit every branch: signs, zero, tiny, huge, NaN, infinities
ANY = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                st.sampled_from([0.0, -0.0, 1e-300, -1e-13, math.pi, -math.pi, 3 * math.pi]))

#: quaternions on which numpy's AVX-512 arctan2 and libm's atan2 give different last bits
#: (found on an AMD EPYC, numpy 2.4.6: 2.413886693557811 against 2.4138866935578105)
YAW_ULP_APART = [(0.0, 0.0, 1.015471459683749e+16, 9045765956948072.0),
                 (0.0, 0.0, 1063205512535723.0, 158553988914048.0)]


def same(a, b) -> bool:
    """Bitwise equal, NaN equal to NaN (the ``exact`` contract)."""
    return Contract(Kind.EXACT, "").holds(a, b)


@settings(max_examples=examples(200), deadline=None)
@given(st.lists(ANY, min_size=1, max_size=30))
def test_wrap_angle_is_one_body_for_a_float_and_an_array(xs):
    arr = np.array(xs)
    with np.errstate(invalid="ignore"):
        got = wrap_angle(arr)
    want = []
    for x in xs:
        try:
            want.append(wrap_angle(x))
        except ValueError:  # not reached: Python's float % of inf is NaN, as numpy's
            want.append(math.nan)
    assert same(got, want)
    fin = np.isfinite(arr)
    assert np.all((got[fin] >= -math.pi) & (got[fin] < math.pi))


@settings(max_examples=examples(200), deadline=None)
@given(st.lists(st.tuples(ANY, ANY, ANY, ANY), min_size=1, max_size=20))
def test_quaternion_normalisation_twins(qs):
    q = np.array(qs)
    got, ok = quat_normalise_batch(q)
    for i, row in enumerate(qs):
        one = quat_normalise(row)
        assert (one is not None) == bool(ok[i])
        if one is not None:
            contract("quat_normalise").check(got[i], one)


@settings(max_examples=examples(200), deadline=None)
@given(st.lists(st.tuples(ANY, ANY, ANY, ANY), min_size=1, max_size=20))
@example(YAW_ULP_APART)
def test_yaw_twins(qs):
    with np.errstate(invalid="ignore", over="ignore"):
        got = yaw_batch(np.array(qs))
    want = []
    for row in qs:
        try:
            want.append(yaw_of(row))
        except (ValueError, OverflowError):
            want.append(math.nan)
    contract("yaw").check(got, want)


@settings(max_examples=examples(100), deadline=None)
@given(st.integers(1, 6).flatmap(lambda n: st.tuples(
    st.lists(st.lists(ANY, min_size=n, max_size=n), min_size=n, max_size=n),
    st.lists(st.lists(ANY, min_size=n, max_size=n), min_size=1, max_size=8))))
def test_weight_matrix_product_twins(wx):
    W, X = wx
    Wt = tuple(tuple(r) for r in W)
    with np.errstate(invalid="ignore", over="ignore"):
        got = matvec_batch(Wt, np.array(X))
    for i, x in enumerate(X):
        contract("matvec").check(got[i], matvec(Wt, list(x)))


@settings(max_examples=examples(200), deadline=None)
@given(st.lists(st.tuples(ANY, st.booleans(), ANY, ANY), min_size=1, max_size=30),
       st.sampled_from([0.0, 1.0, 2.0, 5.0]), st.sampled_from([0.0, 0.05, 1.0]))
def test_warning_evidence_and_level_twins(rows, sigma, floor):
    params = Params.of(EstimatorConfig(warning_sigma=sigma, warning_floor=floor))
    th = params.alarm
    lv, valid, alpha, se = (np.array(c) for c in zip(*rows))
    with np.errstate(invalid="ignore"):
        got = warning_evidence_batch(lv, valid.astype(bool), alpha, se, th)
    want = [warning_evidence(a, bool(b), c, d, th) for a, b, c, d in rows]
    contract("warning_evidence").check(got, [bool(w) for w in want])
    alarm = np.array([bool(r[1]) for r in rows])
    contract("level_of").check(level_batch(alarm, got), [float(level_of(a, w))
                                                        for a, w in zip(alarm.tolist(), want)])


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(st.tuples(st.floats(1e-3, 1.0), st.integers(3, 5000)), min_size=1,
                max_size=30))
def test_noise_inflation_twins(rows):
    q = np.array([r[0] for r in rows])
    n = np.array([float(r[1]) for r in rows])
    got = noise.inflation_batch(q, n)
    contract("inflation").check(got, [noise.inflation(a, b) for a, b in rows])


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3)),
                min_size=1, max_size=10),
       st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(0.1, 1)),
       st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-50, 50)))
def test_moving_fields_into_a_frame_twins(pts, q, tr):
    """The scalar move (the node's) and the batch one (scipy's Rotation) agree to rounding."""
    qn = np.array(q) / np.linalg.norm(q)
    pos = np.array(pts)
    d = {"pos": pos.copy(), "vel": pos.copy(), "quat": np.tile(qn, (len(pts), 1))}
    frames._move_batch(d, np.arange(len(pts)), np.array(tr), qn)
    for i, p in enumerate(pts):
        f = Fields(0.0, pos=tuple(p), vel=tuple(p), quat=tuple(qn.tolist()))
        frames._move(f, (tr, tuple(qn.tolist())))
        contract("_move").check(d["pos"][i], f.pos, "pos")
        contract("_move").check(d["vel"][i], f.vel, "vel")
        # a quaternion and its negative are one rotation
        sign = 1.0 if np.dot(d["quat"][i], f.quat) >= 0 else -1.0
        contract("_move").check(sign * d["quat"][i], f.quat, "quat")


@settings(max_examples=examples(200), deadline=None)
@given(st.lists(st.lists(ANY, min_size=3, max_size=3), min_size=1, max_size=20),
       st.sampled_from([2.0, 1.0, math.inf, 3.0]))
@example([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1e300, 1e300, 0.0], [1e-300, 0.0, 0.0],
          [math.nan, 0.0, 0.0], [math.inf, 1.0, 0.0], [0.7071, 1e-9, 2.5]], 2.0)
def test_log_norm_twins(rows, p):
    """ln ||dx||_p per sample (the node's) and per array (the replay's): one log apart."""
    dx = np.array(rows)
    with np.errstate(all="ignore"):
        got = log_norm_batch(dx, p)
    one = log_norm_fn(p)
    want = [math.nan if (v := one(r)) is None else v for r in rows]
    contract("log_norm_fn").check(got, want)


def test_the_ulp_contract_passes_an_ulp_and_fails_a_wrong_twin():
    """The yaw pair on the inputs where numpy and libm differ passes by its bound; a twin
    off by 1e-9 relative (millions of ulps), or by one ulp more than the bound, fails."""
    q = np.array(YAW_ULP_APART)
    want = np.array([yaw_of(r) for r in YAW_ULP_APART])
    got = yaw_batch(q)
    yaw = contract("yaw")
    yaw.check(got, want)
    assert yaw.holds(np.nextafter(want, np.inf), want)  # an ulp: within the bound
    assert not yaw.holds(want * (1.0 + 1e-9), want)
    over = want.copy()
    for _ in range(TRANSCENDENTAL_ULPS + 1):
        over = np.nextafter(over, np.inf)
    assert not yaw.holds(over, want)
    assert ulp_distance(over, want).tolist() == [TRANSCENDENTAL_ULPS + 1] * len(want)
    # across zero, and NaN or infinity on one side only
    assert ulp_distance(np.array([5e-324]), np.array([-5e-324])).tolist() == [2]
    assert not yaw.holds([math.nan], [0.0]) and not yaw.holds([math.inf], [1e308])
    assert yaw.holds([math.nan, -math.inf], [math.nan, -math.inf])
    # the exact contract takes no ulp at all
    assert not contract("quat_normalise").holds(np.nextafter(want, np.inf), want)


def twin_pairs() -> list[tuple[str, str, str]]:
    """Every (module, scalar, batch) pair of module-level functions in the package: a
    ``name_batch`` beside ``name`` (or ``name_step``, ``name_of``, ``name_fn``)."""
    out = []
    for p in sorted(PKG.rglob("*.py")):
        names = {n.name for n in ast.parse(p.read_text(encoding="utf-8")).body
                 if isinstance(n, ast.FunctionDef)}
        for n in sorted(names):
            if n.endswith("_batch"):
                base = n[:-len("_batch")]
                for scalar in (base, f"{base}_step", f"{base}_of", f"{base}_fn"):
                    if scalar in names:
                        out.append((str(p.relative_to(PKG)), scalar, n))
                        break
    return out


def compared(a: str, b: str, texts: list[str]) -> bool:
    """Whether one of ``texts`` names both twins (a step's batch rules: through the scan
    over rows that applies them, ``name_rows``) and checks them through the pair's
    contract (``contract("a")``)."""
    others = [b] + ([a[:-len("_step")] + "_rows"] if a.endswith("_step") else [])
    return any(re.search(rf"\b{a}\b", t) and any(re.search(rf"\b{o}\b", t) for o in others)
               and f'contract("{a}")' in t for t in texts)


def test_every_twin_pair_has_a_contract_and_is_checked_through_it():
    """A pair is compared where a test names both and checks them by the pair's contract
    (here, or its stage's property test); no contract names a pair that is gone."""
    texts = [p.read_text(encoding="utf-8") for p in TESTS.glob("test_*.py")]
    pairs = twin_pairs()
    assert len(pairs) >= 10  # the scan sees the package's pairs
    assert sorted(TWINS) == sorted(pairs)
    untested = [f"{m}: {a} / {b}" for m, a, b in pairs if not compared(a, b, texts)]
    assert untested == [], untested
    # the predicate tells a compared pair from one a test only half names
    assert compared("spin", "spin_batch", ['contract("spin").check(spin(x), spin_batch(xs))'])
    assert not compared("spin", "spin_batch", ["spin(x) == spin_batch(xs)[0]"])
    assert not compared("spin", "spin_batch", ['contract("spin")', "spinning_batch(x)"])
    assert compared("turn_step", "turn_batch",
                    ['turn_step(a) == turn_rows(b); contract("turn_step")'])


def doc_contracts() -> dict[tuple[str, str, str], str]:
    """The twin table of doc/architecture.md: ``| `module` | `scalar` / `batch` | contract |``."""
    rows = re.findall(r"^\| `([\w/]+\.py)` \| `(\w+)` / `(\w+)` \| ([^|]+?) \|",
                      DOC.read_text(encoding="utf-8"), flags=re.M)
    return {(m, a, b): c.strip() for m, a, b, c in rows}


def test_the_architecture_doc_states_each_pairs_contract():
    assert doc_contracts() == {k: c.describe() for k, c in TWINS.items()}


def test_the_twins_hold_with_numpys_dispatch_narrowed():
    """The same twin tests in a child whose numpy dispatches no SIMD kernel beyond its
    baseline (``NPY_DISABLE_CPU_FEATURES``, as far as it goes on this CPU): the contracts
    hold on whichever kernels a machine has. The child's header names them."""
    env = narrowed_env()
    if env is None:
        pytest.skip("numpy dispatches nothing beyond its baseline on this CPU: "
                    "the suite already ran on the narrowest kernels")
    env["PYTHONPATH"] = ""
    here = simd_report()
    args = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
            "-p", "no:launch_testing", "-p", "no:launch_ros", "-o", "addopts=",
            str(Path(__file__)), "-k", "not narrowed"]
    r = subprocess.run(args, cwd=TESTS, env=env, capture_output=True, text=True, timeout=600)
    narrowed = next((ln for ln in r.stdout.splitlines() if ln.startswith("numpy ")), "")
    assert r.returncode == 0, f"as is: {here}\nnarrowed: {narrowed}\n{r.stdout[-3000:]}"
    assert "disabled" in narrowed and narrowed != here, narrowed
