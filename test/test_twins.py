"""The scalar and batch twins: each pair gives the same bits, and none is left untested.

A rule the node runs per message has a scalar form (Python floats: a numpy call on one
float costs about ten times the arithmetic) beside its batch form (the replay's arrays).
Where one body serves both at no cost, there is one body (``wrap_angle``). Each pair
left is compared here or in its stage's own property test, on inputs that hit its
branches, NaN and infinities included; the last test finds every pair in the package
and fails on one no test compares.
"""

from __future__ import annotations

import ast
import math
import re
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from props import examples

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
from falm_monitor.estimator.state import Params

PKG = Path(__file__).resolve().parents[1] / "falm_monitor"
TESTS = Path(__file__).resolve().parent

#: floats that hit every branch: signs, zero, tiny, huge, NaN, infinities
ANY = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                st.sampled_from([0.0, -0.0, 1e-300, -1e-13, math.pi, -math.pi, 3 * math.pi]))


def same(a, b) -> bool:
    """Bitwise equal, NaN equal to NaN."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    return a.shape == b.shape and bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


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
            assert same(got[i], one)


@settings(max_examples=examples(200), deadline=None)
@given(st.lists(st.tuples(ANY, ANY, ANY, ANY), min_size=1, max_size=20))
def test_yaw_twins(qs):
    with np.errstate(invalid="ignore", over="ignore"):
        got = yaw_batch(np.array(qs))
    want = []
    for row in qs:
        try:
            want.append(yaw_of(row))
        except (ValueError, OverflowError):
            want.append(math.nan)
    assert same(got, want)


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
        assert same(got[i], matvec(Wt, list(x)))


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
    assert got.tolist() == [bool(w) for w in want]
    alarm = np.array([bool(r[1]) for r in rows])
    assert level_batch(alarm, got).tolist() == [float(level_of(a, w))
                                                 for a, w in zip(alarm.tolist(), want)]


@settings(max_examples=examples(100), deadline=None)
@given(st.lists(st.tuples(st.floats(1e-3, 1.0), st.integers(3, 5000)), min_size=1,
                max_size=30))
def test_noise_inflation_twins(rows):
    q = np.array([r[0] for r in rows])
    n = np.array([float(r[1]) for r in rows])
    got = noise.inflation_batch(q, n)
    assert same(got, [noise.inflation(a, b) for a, b in rows])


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
        np.testing.assert_allclose(d["pos"][i], f.pos, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(d["vel"][i], f.vel, rtol=1e-12, atol=1e-9)
        # a quaternion and its negative are one rotation
        sign = 1.0 if np.dot(d["quat"][i], f.quat) >= 0 else -1.0
        np.testing.assert_allclose(sign * d["quat"][i], f.quat, atol=1e-12)


def twin_pairs() -> list[tuple[str, str, str]]:
    """Every (module, scalar, batch) pair of module-level functions in the package: a
    ``name_batch`` beside ``name`` (or ``name_step``, ``name_of``)."""
    out = []
    for p in sorted(PKG.rglob("*.py")):
        names = {n.name for n in ast.parse(p.read_text(encoding="utf-8")).body
                 if isinstance(n, ast.FunctionDef)}
        for n in sorted(names):
            if n.endswith("_batch"):
                base = n[:-len("_batch")]
                for scalar in (base, f"{base}_step", f"{base}_of"):
                    if scalar in names:
                        out.append((str(p.relative_to(PKG)), scalar, n))
                        break
    return out


def compared(a: str, b: str, texts: list[str]) -> bool:
    """Whether one of ``texts`` names both twins (a step's batch rules: through the scan
    over rows that applies them, ``name_rows``)."""
    others = [b] + ([a[:-len("_step")] + "_rows"] if a.endswith("_step") else [])
    return any(re.search(rf"\b{a}\b", t) and any(re.search(rf"\b{o}\b", t) for o in others)
               for t in texts)


def test_every_twin_pair_is_compared_by_a_test():
    """A pair is compared where a test names both (here, or its stage's property test)."""
    texts = [p.read_text(encoding="utf-8") for p in TESTS.glob("test_*.py")]
    pairs = twin_pairs()
    assert len(pairs) >= 10  # the scan sees the package's pairs
    untested = [f"{m}: {a} / {b}" for m, a, b in pairs if not compared(a, b, texts)]
    assert untested == [], untested
    # the predicate tells a compared pair from one a test only half names
    assert compared("spin", "spin_batch", ["spin(x) == spin_batch(xs)[0]"])
    assert not compared("spin", "spin_batch", ["spin(x) == 1", "spinning_batch(x)"])
    assert compared("turn_step", "turn_batch", ["turn_step(a) == turn_rows(b)"])
