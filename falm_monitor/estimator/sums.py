"""Window sums of the batch path: chunked prefix sums whose origins move with the chunk.

The batch twin of the streaming running sums (:mod:`.streaming`). A global
``cumsum`` would lose the 1e-9 parity on long series (its rounding grows with the
series); these prefixes restart every chunk, and windows whose prefix difference
lost its digits to a spike are summed from dyadic block sums instead.

Notation (as in :mod:`.state`): rows ``0..N-1`` of ``T`` (stamps) and ``L`` (log
norms) are the carried window followed by the new rows; ``k0`` is the first new
row; ``s[j]`` is the first row of the window of new row ``k0 + j``; a *segment*
starts at each reset (``seg_starts``). ``K`` is the chunk of the prefix sums (at
least 16 windows), ``Kq`` the sub-chunk of the increment sum (at least 2
windows). ``x = t - origin``, ``y = l - origin``; ``q = (Y - c dt)^2 / dt`` is the
shifted square of the increment ``(dt, Y)`` ending at a row, with ``c`` its
chunk's mean rate.

It avoids what is slow in numpy: np.cumsum (a sequential loop, about ten times
an elementwise add), np.where and boolean indexing over whole arrays, and fresh
temporaries. Rare cases are found with one reduction and handled on their rows.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from itertools import islice

import numpy as np

from .state import EstimatorState

BLOCK = 8  # rows per block of the blocked prefix sums
# sum x^2 more than this times the centred sum costs the window's dxx a relative
# 1e4 eps (2e-12); a regular window in its chunk stays near 800 (module docstring)
_ILL = 1e4


def prefix_chunks(a: np.ndarray, K: int) -> None:
    """In place: inclusive prefix sums within every K-row chunk of each row of ``a``.

    ``a`` is C-contiguous with shape (q, F), F a multiple of K, K of ``BLOCK``.
    Blocks of ``BLOCK`` rows are summed with vector adds across all blocks at once,
    then each block gets the sum of the blocks before it in its chunk (a cumsum
    over block totals only): about twice as fast as ``np.cumsum``, whose loop is
    sequential, with rounding of the same size.
    """
    B = BLOCK
    v = a.reshape(-1, B)
    for j in range(1, B):
        np.add(v[:, j], v[:, j - 1], out=v[:, j])
    if K > B:
        before = np.zeros((a.size // K, K // B))  # exclusive prefix of block totals
        np.cumsum(v[:, B - 1].reshape(-1, K // B)[:, :-1], axis=1, out=before[:, 1:])
        # one contiguous add (a broadcast over blocks of 8 would loop 8 at a time)
        a += np.repeat(before.reshape(-1), B).reshape(a.shape)


def chunkwise(op, a: np.ndarray, per_chunk: np.ndarray, K: int, out: np.ndarray) -> None:
    """``out = op(a, per_chunk[row // K])`` without building the per-row array."""
    n = len(a)
    full = n // K
    if full:
        op(a[:full * K].reshape(full, K), per_chunk[:full, None],
           out=out[:full * K].reshape(full, K))
    if full * K < n:
        op(a[full * K:], per_chunk[full], out=out[full * K:])


def window_starts(seg: np.ndarray, w: float, first: int = 0) -> np.ndarray:
    """``searchsorted(seg, seg - w, 'left')[first:]`` for a strictly increasing ``seg``.

    The first row of each row's window (``t_i >= t_k - w``). Searches every 64th
    row, steps the rows between by one (exact for steady sampling), verifies
    every row and searches again only where the step guess was wrong.
    """
    cut = seg[first:] - w
    n = len(cut)
    if n < 256:
        return np.searchsorted(seg, cut, side="left")
    i = np.arange(n)
    s = np.repeat(np.searchsorted(seg, cut[::64], side="left"), 64)[:n]
    s += i & 63
    i += first
    np.minimum(s, i, out=s)
    # s[i] is right iff seg[s] >= cut > seg[s - 1]; at s = 0, seg[-1] (the largest
    # stamp) fails the second test and that row is searched again: harmless
    ok = seg.take(s) >= cut
    ok &= seg.take(s - 1) < cut
    if not ok.all():
        bad = np.flatnonzero(~ok)
        s[bad] = np.searchsorted(seg, cut[bad], side="left")
    return s


def range_sums(q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``q[lo:hi].sum()`` for each pair, from dyadic block sums (a segment tree).

    Each range is the sum of at most two blocks a level, never a difference of
    prefix sums, so a huge value outside a range costs it nothing; O(log n) per
    range.
    """
    out = np.zeros(len(lo))
    lo = lo.copy()
    hi = hi.copy()
    level = q
    while True:
        act = lo < hi
        if not act.any():
            return out
        m = np.flatnonzero(act & (lo & 1).astype(bool))
        out[m] += level[lo[m]]
        lo[m] += 1
        m = np.flatnonzero(act & (hi & 1).astype(bool))
        hi[m] -= 1
        out[m] += level[hi[m]]
        lo >>= 1
        hi >>= 1
        if len(level) % 2:
            level = np.append(level, 0.0)
        level = level[0::2] + level[1::2]


@dataclass
class _Chunks:
    """How the rows are cut for the prefix sums, and each row's origin."""

    N: int
    K: int  # rows per chunk
    starts: np.ndarray  # first row of each chunk
    oi: np.ndarray | None  # origin row of each row (several segments), else None
    c_t: np.ndarray | None  # origin stamp of each chunk (one segment)
    c_l: np.ndarray | None  # origin log norm of each chunk (one segment)
    rate: np.ndarray  # mean rate of each chunk: the shift c of its increment sum


def _chunks(T: np.ndarray, L: np.ndarray, seg_starts: np.ndarray, dT: np.ndarray,
            dL: np.ndarray, nmax: int) -> _Chunks:
    N = len(T)
    # K >= 16 windows: few windows cross a chunk boundary, and the rounding of a
    # window sum (about 12 eps (K/n)^3 of its centred value) stays near 1e-11.
    K = 64
    while K < 16 * nmax and K < N:
        K *= 2
    if K >= N:  # one chunk: pad to a block only
        K = -(-N // BLOCK) * BLOCK
    nch = -(-N // K)
    starts = np.arange(nch) * K
    with np.errstate(divide="ignore", invalid="ignore"):
        if len(seg_starts) == 1:
            # the origin of a chunk: its middle stamp and its mean log norm, so that
            # the centred values are small (a glitch at its first row, say, would
            # otherwise offset every y of the chunk and cost Dxy digits)
            oi = None
            c_t = T[np.minimum(starts + K // 2, N - 1)]
            c_l = np.add.reduceat(L, starts) / np.diff(np.append(starts, N))
            ends = np.minimum(starts + K, N) - 1  # the chunk's end points tell its rate
            rate = (L[ends] - L[starts]) / (T[ends] - T[starts])
        else:
            # a row's origin is the first row of its chunk or of its segment, whichever
            # is later: the short windows after a reset are as exact as the streaming
            # path's
            seg0 = np.repeat(seg_starts, np.diff(np.append(seg_starts, N)))
            oi = np.maximum(np.repeat(starts, K)[:N], seg0)
            c_t = c_l = None
            rate = np.add.reduceat(dL, starts) / np.add.reduceat(dT, starts)
    rate[~np.isfinite(rate)] = 0.0
    return _Chunks(N, K, starts, oi, c_t, c_l, rate)


def _centred_prefix(T: np.ndarray, L: np.ndarray, ch: _Chunks) -> np.ndarray:
    """Prefix sums of X, Y, XX, XY, YY within each chunk, as a (5, F) array."""
    N, K = ch.N, ch.K
    W = np.empty((5, len(ch.starts) * K))
    W[:, N:] = 0.0
    X, Y = W[0, :N], W[1, :N]
    if ch.oi is None:
        chunkwise(np.subtract, T, ch.c_t, K, X)
        chunkwise(np.subtract, L, ch.c_l, K, Y)
    else:
        np.subtract(T, T.take(ch.oi), out=X)
        np.subtract(L, L.take(ch.oi), out=Y)
    np.multiply(X, X, out=W[2, :N])
    np.multiply(X, Y, out=W[3, :N])
    np.multiply(Y, Y, out=W[4, :N])
    prefix_chunks(W, K)
    return W


def increments_q(dT: np.ndarray, dL: np.ndarray, rate: np.ndarray, K: int,
                 seg_starts: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``(dL - c dt)^2 / dt`` of each row's increment, c = its chunk's rate (0: none)."""
    chunkwise(np.multiply, dT, rate, K, out)
    np.subtract(dL, out, out=out)
    np.multiply(out, out, out=out)
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(out, dT, out=out)
    out[seg_starts] = 0.0
    return out


def _increment_sums(dT: np.ndarray, dL: np.ndarray, seg_starts: np.ndarray, ch: _Chunks,
                    s: np.ndarray, k0: int, nmax: int) -> np.ndarray:
    """``sum q`` over increments ``s+1..k`` of each new row's window.

    Q's prefix restarts every sub-chunk of ``Kq`` rows, so it stays of the size
    of a window's sum (a positive sum over 16 windows would cost beta a digit);
    when ``s`` lies in the sub-chunk before ``k``'s, the sum over the rows after
    ``s`` in that sub-chunk is added. An increment elsewhere in the sub-chunk of
    ``s`` that dwarfs a window's (a spike) makes the prefixes inexact: those
    windows are summed from dyadic block sums (:func:`range_sums`).
    """
    N = ch.N
    Kq = 8
    while Kq < 2 * nmax and Kq < N:
        Kq *= 2
    sub = np.arange(0, N, Kq)
    Fq = len(sub) * Kq
    PQ = np.empty((2, Fq))  # row 0: prefix within sub-chunks; row 1: suffix after r
    PQ[0, N:] = 0.0
    increments_q(dT, dL, ch.rate, ch.K, seg_starts, PQ[0, :N])
    prefix_chunks(PQ[:1], Kq)
    P2 = PQ.reshape(2, -1, Kq)
    np.subtract(P2[0], P2[0, :, -1:], out=P2[1])
    e = np.repeat(sub - 1, Kq)[k0:N]  # last row before the newest row's sub-chunk
    idx = np.multiply(s <= e, Fq, dtype=np.intp)
    idx += s
    sq = PQ.reshape(-1).take(idx)
    np.subtract(PQ[0, k0:N], sq, out=sq)
    tot = P2[0, :, -1]
    if tot.max() > CANCEL * sq.min():
        lost = np.flatnonzero(tot.take(s // Kq) > CANCEL * sq)
        if len(lost):
            q = increments_q(dT, dL, ch.rate, ch.K, seg_starts, np.empty(N))
            sq[lost] = range_sums(q, s[lost] + 1, lost + (k0 + 1))
    return sq


def _window_prefix_sums(W: np.ndarray, ch: _Chunks, s: np.ndarray, k0: int,
                        T: np.ndarray, L: np.ndarray, sq: np.ndarray) -> np.ndarray:
    """Return sums of X, Y, XX, XY, YY over rows ``s..k`` of each window, (5, M), k's origin.

    The difference of the prefix at ``k`` and the one before ``s`` (0 where ``s``
    starts a chunk). A window spans at most two chunks; for one that starts in
    the chunk before its own, the older part is shifted into the newer origin,
    and its increments in ``sq`` are converted to the newer rate with
    ``(Y - cb d)^2/d = (Y - ca d)^2/d + (ca - cb) (2 Y - (ca + cb) d)``.
    """
    K, N, starts = ch.K, ch.N, ch.starts
    G = np.take(W, s - 1, axis=1)
    lo = np.searchsorted(s, starts, side="left")
    hi = np.searchsorted(s, starts, side="right")
    for a, b in zip(lo.tolist(), hi.tolist()):
        if b > a:
            G[:, a:b] = 0.0
    # windows starting in the chunk before their own: rows starts[c].. of chunk c up
    # to the first whose s reaches starts[c] (s is non-decreasing)
    ci = np.concatenate([np.arange(max(int(starts[c]) - k0, 0), int(lo[c]))
                         for c in range(1, len(starts))] or [np.zeros(0, dtype=np.intp)])
    ci = ci.astype(np.intp)
    Gc = G[:, ci] if len(ci) else None
    sums = np.subtract(W[:, k0:N], G, out=G)
    if not len(ci):
        return sums
    sx, sy, sxx, sxy, syy = sums
    kc = ci + k0
    sc = s[ci]
    ck = kc // K
    cs = sc // K
    a_end = (cs + 1) * K - 1  # last row of the older chunk
    ax, ay, axx, axy, ayy = W[:, a_end] - Gc
    bx, by, bxx, bxy, byy = W[:, kc]
    na = (a_end - sc + 1).astype(float)
    if ch.oi is None:  # older origin in the newer one
        dt = ch.c_t[cs] - ch.c_t[ck]
        dl = ch.c_l[cs] - ch.c_l[ck]
    else:
        dt = T[ch.oi[sc]] - T[starts[ck]]
        dl = L[ch.oi[sc]] - L[starts[ck]]
    # rows of the older chunk in the newer origin: x' = x + dt, y' = y + dl
    sx[ci] = bx + ax + na * dt
    sy[ci] = by + ay + na * dl
    sxx[ci] = bxx + axx + 2.0 * dt * ax + na * dt * dt
    sxy[ci] = bxy + axy + dt * ay + dl * ax + na * dt * dl
    syy[ci] = byy + ayy + 2.0 * dl * ay + na * dl * dl
    ca, cb = ch.rate[cs], ch.rate[ck]
    sq[ci] += (ca - cb) * (2.0 * (L[a_end] - L[sc]) - (ca + cb) * (T[a_end] - T[sc]))
    return sums


def _short_windows(T: np.ndarray, L: np.ndarray, s: np.ndarray, n: np.ndarray, k0: int,
                   short: np.ndarray, dxx: np.ndarray, dxy: np.ndarray, dyy: np.ndarray,
                   bnum: np.ndarray) -> None:
    """Sum windows far shorter than a chunk directly about their newest row.

    (Filling after a reset, sparse data: their origin would be up to K rows away.)
    """
    N = len(T)
    ks, ns = short + k0, n[short]
    tk, lk = T[ks], L[ks]
    with np.errstate(divide="ignore", invalid="ignore"):
        a_rate = (lk - L[s[short]]) / (tk - T[s[short]])
    zx = np.zeros(len(short))
    zy, zxx, zxy, zyy, zq = zx.copy(), zx.copy(), zx.copy(), zx.copy(), zx.copy()
    for j in range(1, int(ns.max())):
        m = j < ns
        idx = np.where(m, ks - j, ks)
        xj = np.where(m, T[idx] - tk, 0.0)
        yj = np.where(m, L[idx] - lk, 0.0)
        zx += xj
        zy += yj
        zxx += xj * xj
        zxy += xj * yj
        zyy += yj * yj
        nxt = np.minimum(idx + 1, N - 1)  # the increment idx -> idx + 1
        dtj = T[nxt] - T[idx]
        with np.errstate(divide="ignore", invalid="ignore"):
            rj = (L[nxt] - L[idx]) - a_rate * dtj
            zq += np.where(m, rj * rj / np.where(m, dtj, 1.0), 0.0)
    nsf = ns.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        dxx[short] = zxx - zx * zx / nsf
        dxy[short] = zxy - zx * zy / nsf
        dyy[short] = zyy - zy * zy / nsf
    bnum[short] = zq


def window_sums(T: np.ndarray, L: np.ndarray, seg_starts: np.ndarray, s: np.ndarray,
                k0: int) -> tuple[np.ndarray, ...]:
    """Centred window sums over rows ``s[j]..k0+j`` (inclusive) for each new row j.

    Returns (n, dxx, dxy, dyy, bnum, span): window counts, centred ``sum (x -
    mean)^2``, ``sum (x - mean)(y - mean)`` and ``sum (y - mean)^2``, ``bnum =
    sum over the window's increments of (Y - a dt)^2 / dt`` with ``a`` the
    window's mean rate (the numerator of beta in :func:`.rules.indicators`), and
    the window's time span. A segment's first row has no increment.
    """
    N = len(T)
    n = np.arange(k0 + 1, N + 1)
    n -= s
    nmax = int(n.max(initial=1))
    dT = np.empty(N)
    dL = np.empty(N)
    np.subtract(T[1:], T[:-1], out=dT[1:])
    np.subtract(L[1:], L[:-1], out=dL[1:])
    dT[seg_starts] = 0.0
    dL[seg_starts] = 0.0
    ch = _chunks(T, L, seg_starts, dT, dL, nmax)
    W = _centred_prefix(T, L, ch)
    sq = _increment_sums(dT, dL, seg_starts, ch, s, k0, nmax)
    sx, sy, sxx, sxy, syy = _window_prefix_sums(W, ch, s, k0, T, L, sq)
    nf = n.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        dxx = sx * sx
        dxx /= nf
        np.subtract(sxx, dxx, out=dxx)
        dxy = sx * sy
        dxy /= nf
        np.subtract(sxy, dxy, out=dxy)
        dyy = sy * sy
        dyy /= nf
        np.subtract(syy, dyy, out=dyy)
        # (sum Y - c T)^2 / T over the window, c the shift of the newest row's chunk
        span = T.take(s)
        np.subtract(T[k0:], span, out=span)
        s_r = L.take(s)
        np.subtract(L[k0:], s_r, out=s_r)
        c_k = np.repeat(ch.rate, ch.K)[k0:N]
        c_k *= span
        s_r -= c_k
        s_r *= s_r
        s_r /= span
        bnum = np.subtract(sq, s_r, out=s_r)
    # windows far shorter than a chunk (filling after a reset, sparse data), and
    # windows whose stamps sit far from their chunk's origin compared with their own
    # span (a burst of close stamps: sum x^2 dwarfs the centred sum and its digits
    # cancel) are summed directly about their newest row
    short = n * 64 <= ch.K
    with np.errstate(invalid="ignore"):
        ill = sxx > _ILL * dxx
    if ill.any():
        short |= ill
    rows = np.flatnonzero(short) if short.any() else ()
    if len(rows):
        _short_windows(T, L, s, n, k0, rows, dxx, dxy, dyy, bnum)
    return n, dxx, dxy, dyy, bnum, span


# -- the streaming path's exact recomputation (the same sums, one pass) --------------
RECOMPUTE_MIN = 256  # recompute the running sums at most this often (and every 2n)
# a difference of sums whose terms exceed its value by this much is recomputed: its
# rounding (eps times the terms) would exceed 1e-12 of the value
CANCEL = 1e4


def recompute(s: EstimatorState) -> None:
    """Re-centre and recompute the running sums exactly from the window.

    The origin moves to the oldest sample, and the shift rate ``c`` of the
    increment sum ``sum (Y - c dt)^2 / dt`` to the window's mean rate: beta is the
    small difference of that sum and ``(sum Y - c T)^2 / T``, which stays well
    conditioned only while ``c`` is close to the rate itself.
    """
    win = s.win
    s.since = 0
    if not win:
        s.sx = s.sy = s.sxx = s.sxy = s.syy = s.sq = 0.0
        return
    t0, l0 = win[0][0], win[0][1]
    s.t0, s.l0 = t0, l0
    span = win[-1][0] - t0
    c = (win[-1][1] - l0) / span if span > 0 else 0.0
    c = c if math.isfinite(c) else 0.0
    s.c = c
    sx = sy = sxx = sxy = syy = sq = 0.0
    rows = [win[0]]
    ta, la = t0, l0
    for e in islice(win, 1, None):
        tb, lb = e[0], e[1]
        d = tb - ta
        r = (lb - la) - c * d
        q = r * r / d
        rows.append((tb, lb, q, e[3], e[4]))
        x = tb - t0
        y = lb - l0
        sx += x
        sy += y
        sxx += x * x
        sxy += x * y
        syy += y * y
        sq += q
        ta, la = tb, lb
    s.win = deque(rows)
    s.sx, s.sy, s.sxx, s.sxy, s.syy, s.sq = sx, sy, sxx, sxy, syy, sq
