"""Numba kernels of the DEM (float64, parallel over ``numba.get_num_threads()`` threads).

Data layout: per-grain arrays of shape (N, 3) or (N,); a half neighbour list (pair (i, j)
with i < j is pair k, ``pair_i[k] = i``, ``nbr[k] = j``) in compressed rows and in two parts:
the pairs in contact at the rebuild (hot: row i's are k in ``first[i]:first[i + 1]``, all
below ``hot_end``), then the others (cold: ``firstc[i]:firstc[i + 1]``). The tangential
displacement of pair k is ``hist[:, k]`` (three rows, one a component, so that a step reads
them as vectors). A grain's own row is its pairs with force +pf; ``rinc[rfirst[i]:rfirst[i + 1]]``
are the pairs where grain i is the partner (force −pf), hot ones before ``rcold[i]``
(``incidence``): no per-pair sign or index for the row's own pairs, which are contiguous.

One step of velocity Verlet is ``_start`` (half kick, drift) → pair forces → ``_finish`` (sum
forces, walls, gravity, half kick). A step is two passes: ``pair_forces`` computes each pair
independently (no branch, so that LLVM vectorises it, gathering the grains' positions and
velocities) into ``pf``, the hot pairs all, the cold ones by groups where one touches;
``advance`` then takes grain by grain the sum of its pairs, its walls, the second half kick and
the next step's first half kick and drift. Each grain's sum is in one fixed order, so the
trajectory does not depend on the number of threads.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import prange

_opts = dict(cache=True, fastmath=True, nogil=True, boundscheck=False)
# the pair pass must not raise (a ZeroDivisionError would be an exit from the loop, which
# LLVM cannot vectorise); its divisions are guarded by TINY instead
_vec_opts = dict(_opts, error_model="numpy")
# the grain pass sums a grain's ~9 pairs: without reassociation LLVM keeps that loop scalar,
# which is faster for so short a loop than its vector form with a remainder (0.42 against
# 0.57 ms a step on the settled bed)
_sum_opts = dict(_opts, fastmath={"nnan", "ninf", "nsz", "arcp", "contract", "afn"})

FAR_Z = -1.0e3  # where grains that left through the hole wait for reinsertion [m]
TINY = 1.0e-300  # a floor under denominators that are zero only where the result is discarded


@nb.njit(**_opts, inline="always")
def min_image(d, length):
    """A separation along a periodic axis of this length, folded to its nearest image
    (|d| < 1.5 length, as between grains of one box)."""
    if d > 0.5 * length:
        return d - length
    if d < -0.5 * length:
        return d + length
    return d


@nb.njit(**_opts, inline="always")
def _chunk(t, nt, n):
    return (t * n) // nt, ((t + 1) * n) // nt


@nb.njit(**_opts, inline="always")
def _mindlin(s0, s1, s2, n0, n1, n2, vt0, vt1, vt2, dt, kt, flim, gt):
    """Mindlin tangential force of one contact from its displacement ξ = (s0, s1, s2): returns
    (new ξ, force).

    ξ is rotated into the current tangent plane (magnitude kept), then ξ += v_t dt; the force is
    −k_t ξ − gt v_t (gt = cdamp √(k_t m*)), or, past the Coulomb limit μ F_n (``flim``), ξ is
    cut back so that k_t |ξ| = μ F_n and the dashpot is dropped (LIGGGHTS ``tangential
    history``). Written without branches (selects), so that the pair pass vectorises; the
    limit is tested on squares.
    """
    smag2 = s0 * s0 + s1 * s1 + s2 * s2
    sdn = s0 * n0 + s1 * n1 + s2 * n2
    s0 -= sdn * n0
    s1 -= sdn * n1
    s2 -= sdn * n2
    pm2 = s0 * s0 + s1 * s1 + s2 * s2
    sc = math.sqrt(smag2 / max(pm2, TINY)) if pm2 > 0.0 else 1.0
    s0 = s0 * sc + vt0 * dt
    s1 = s1 * sc + vt1 * dt
    s2 = s2 * sc + vt2 * dt
    q2 = s0 * s0 + s1 * s1 + s2 * s2
    slide = kt * kt * q2 > flim * flim
    cut = flim / max(kt * math.sqrt(q2), TINY) if slide else 1.0
    s0 *= cut
    s1 *= cut
    s2 *= cut
    gs = 0.0 if slide else gt
    return s0, s1, s2, -kt * s0 - gs * vt0, -kt * s1 - gs * vt1, -kt * s2 - gs * vt2


@nb.njit(**_opts, inline="always")
def _normal(delta, sqrd, meff, vn, e_eff, cdamp):
    """Hertz normal force with restitution damping, clipped at 0, and √(S_n m*) (S_n = 2 E* √(R* δ),
    sqrd = √(R* δ)): F_n = (2/3) S_n δ − cdamp √(S_n m*) v_n."""
    sn = 2.0 * e_eff * sqrd
    root = math.sqrt(sn * meff)
    fn = max((2.0 / 3.0) * sn * delta - cdamp * root * vn, 0.0)
    return fn, root


@nb.njit(**_vec_opts, forceinline=True)
def _pairs(k_lo, k_hi, x, v, w, rad, mass, pair_i, nbr, hist, pf, lx, ly, e_eff, g_eff, cdamp, mu, dt, friction):
    """Hertz–Mindlin force of the pairs k_lo <= k < k_hi of the list: pf[0:3, k] the force on
    grain pair_i[k] (its partner nbr[k] takes −pf[0:3, k]); with ``friction``, pf[3:6, k] =
    n × F_t, whose torque on each partner is −r n × F_t. The history hist[:, k] is updated;
    a pair not in contact gets zero force and zero history.

    Normal: F = (4/3) E* √R* δ^{3/2} + cdamp √(S_n m*) (−v_n), S_n = 2 E* √(R* δ), clipped at 0.
    Tangential: ``_mindlin`` with k_t = 8 G* √(R* δ), dashpot cdamp √(k_t m*) = cdamp √(4 G*/E*)
    √(S_n m*). cdamp = −2 √(5/6) β ≥ 0. Every pair is computed the same way (a pair out of
    contact has δ = 0), without a branch, so that the loop runs in SIMD lanes. Inlined by LLVM
    (``forceinline``), not by numba: numba's inlining would make the arrays aliases, and a
    parallel loop with aliases loses the noalias marks that let LLVM vectorise; and the loop is
    in here, not around the call, because a call's reference counting would stop it too.
    """
    hlx = 0.5 * lx
    hly = 0.5 * ly
    tfac = cdamp * math.sqrt(4.0 * g_eff / e_eff)
    # unsigned: an index known not to be negative lets LLVM see hist[:, k] and pf[:, k] as
    # contiguous (numba wraps negative signed indices)
    for k in range(np.uint64(k_lo), np.uint64(k_hi)):
        i = pair_i[k]
        j = nbr[k]
        d0 = x[i, 0] - x[j, 0]
        d1 = x[i, 1] - x[j, 1]
        d2 = x[i, 2] - x[j, 2]
        d0 = d0 - lx if d0 > hlx else (d0 + lx if d0 < -hlx else d0)  # min_image, as selects
        d1 = d1 - ly if d1 > hly else (d1 + ly if d1 < -hly else d1)
        ri = rad[i]
        rj = rad[j]
        rs = ri + rj
        r2 = d0 * d0 + d1 * d1 + d2 * d2
        touch = r2 < rs * rs
        r = math.sqrt(max(r2, TINY))
        rinv = 1.0 / r
        n0 = d0 * rinv
        n1 = d1 * rinv
        n2 = d2 * rinv
        delta = rs - r if touch else 0.0
        mi = mass[i]
        mj = mass[j]
        ms = mi + mj
        q = 1.0 / (ms * rs)  # one division for m* = mi mj / ms and R* = ri rj / rs
        meff = mi * mj * rs * q
        sqrd = math.sqrt(ri * rj * ms * q * delta)
        vr0 = v[i, 0] - v[j, 0]
        vr1 = v[i, 1] - v[j, 1]
        vr2 = v[i, 2] - v[j, 2]
        vn = vr0 * n0 + vr1 * n1 + vr2 * n2
        fn, root = _normal(delta, sqrd, meff, vn, e_eff, cdamp)
        f0 = fn * n0
        f1 = fn * n1
        f2 = fn * n2
        if friction:
            wr0 = ri * w[i, 0] + rj * w[j, 0]
            wr1 = ri * w[i, 1] + rj * w[j, 1]
            wr2 = ri * w[i, 2] + rj * w[j, 2]
            # v_t = v_r − v_n n − (wr × n)
            vt0 = vr0 - vn * n0 - (wr1 * n2 - wr2 * n1)
            vt1 = vr1 - vn * n1 - (wr2 * n0 - wr0 * n2)
            vt2 = vr2 - vn * n2 - (wr0 * n1 - wr1 * n0)
            s0, s1, s2, ft0, ft1, ft2 = _mindlin(
                hist[0, k],
                hist[1, k],
                hist[2, k],
                n0,
                n1,
                n2,
                vt0,
                vt1,
                vt2,
                dt,
                8.0 * g_eff * sqrd,
                mu * fn,
                tfac * root,
            )
            keep = 1.0 if touch else 0.0  # out of contact: ξ = 0 (and so F_t = 0)
            hist[0, k] = s0 * keep
            hist[1, k] = s1 * keep
            hist[2, k] = s2 * keep
            ft0 *= keep
            ft1 *= keep
            ft2 *= keep
            f0 += ft0
            f1 += ft1
            f2 += ft2
            pf[3, k] = n1 * ft2 - n2 * ft1
            pf[4, k] = n2 * ft0 - n0 * ft2
            pf[5, k] = n0 * ft1 - n1 * ft0
        pf[0, k] = f0
        pf[1, k] = f1
        pf[2, k] = f2


@nb.njit(**_opts, inline="always")
def _touches(k, x, rad, pair_i, nbr, lx, ly):
    """1 if the grains of pair k overlap."""
    i = pair_i[k]
    j = nbr[k]
    d0 = x[i, 0] - x[j, 0]
    d1 = x[i, 1] - x[j, 1]
    d2 = x[i, 2] - x[j, 2]
    d0 = d0 - lx if d0 > 0.5 * lx else (d0 + lx if d0 < -0.5 * lx else d0)
    d1 = d1 - ly if d1 > 0.5 * ly else (d1 + ly if d1 < -0.5 * ly else d1)
    rs = rad[i] + rad[j]
    return 1 if d0 * d0 + d1 * d1 + d2 * d2 < rs * rs else 0


#: Pairs of the cold part of the list (not in contact at the rebuild) checked together in
#: ``pair_forces``: a group none of whose grains touch, now or at the step before, is skipped.
COLD_GROUP = 8


@nb.njit(parallel=True, **_vec_opts)
def pair_forces(
    x,
    v,
    w,
    rad,
    mass,
    pair_i,
    nbr,
    hist,
    pf,
    hot_end,
    cold_dirty,
    cold_grain,
    lx,
    ly,
    e_eff,
    g_eff,
    cdamp,
    mu,
    dt,
    friction,
    nt,
):
    """The pair forces of a step (``_pairs``) into pf.

    The list's pairs k < hot_end were in contact at the rebuild and are computed every step in
    SIMD lanes. The others (about half the list of a bed: within the skin but apart) are taken
    in groups of COLD_GROUP: only their overlap is tested (positions and radii alone), and the
    group is computed in full only if one of its pairs touches now or touched at the step before
    (``cold_dirty[g]``): a skipped group's forces and histories are zero already. The grains of
    a computed group are marked in ``cold_grain``, so that ``advance`` sums their cold pairs
    (and only theirs: the others' are zero).
    """
    npair = nbr.shape[0]
    ngroup = cold_dirty.shape[0]
    # one parallel region (one barrier a step fewer): each thread takes its share of the hot
    # pairs, then its share of the cold groups; no pair is in two shares
    for t in prange(nt):
        lo, hi = _chunk(t, nt, hot_end)
        _pairs(lo, hi, x, v, w, rad, mass, pair_i, nbr, hist, pf, lx, ly, e_eff, g_eff, cdamp, mu, dt, friction)
        glo, ghi = _chunk(t, nt, ngroup)
        for g in range(glo, ghi):
            k0 = hot_end + COLD_GROUP * g
            k1 = min(k0 + COLD_GROUP, npair)
            touch = 0
            for k in range(k0, k1):
                touch |= _touches(k, x, rad, pair_i, nbr, lx, ly)
            if touch or cold_dirty[g]:
                _pairs(k0, k1, x, v, w, rad, mass, pair_i, nbr, hist, pf, lx, ly, e_eff, g_eff, cdamp, mu, dt, friction)
                for k in range(k0, k1):  # another thread may mark the same grain: it writes 1 too
                    cold_grain[pair_i[k]] = 1
                    cold_grain[nbr[k]] = 1
            cold_dirty[g] = touch


@nb.njit(**_opts, inline="always")
def _pair_sum(i, first, firstc, rfirst, rcold, rinc, pf, cold, friction):
    """Grain i's part of the pair forces: (force, n × F_t summed); its torque is −r_i times the
    second. In one fixed order: its row's hot pairs (first[i]:first[i + 1], force +pf), the hot
    pairs where it is the partner (rinc[rfirst[i]:rcold[i]], force −pf), and, with ``cold``
    only (else their forces are zero), its row's cold pairs and the cold ones where it is the
    partner (``incidence``)."""
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    c0 = 0.0
    c1 = 0.0
    c2 = 0.0
    for part in range(2 if cold else 1):
        lo, hi = (first[i], first[i + 1]) if part == 0 else (firstc[i], firstc[i + 1])
        for k in range(lo, hi):
            a0 += pf[0, k]
            a1 += pf[1, k]
            a2 += pf[2, k]
            if friction:
                c0 += pf[3, k]
                c1 += pf[4, k]
                c2 += pf[5, k]
        qlo, qhi = (rfirst[i], rcold[i]) if part == 0 else (rcold[i], rfirst[i + 1])
        for q in range(qlo, qhi):
            k = rinc[q]
            a0 -= pf[0, k]
            a1 -= pf[1, k]
            a2 -= pf[2, k]
            if friction:
                c0 += pf[3, k]
                c1 += pf[4, k]
                c2 += pf[5, k]
    return a0, a1, a2, c0, c1, c2


@nb.njit(**_opts, inline="always")
def _wall_contact(i, n0, n1, n2, delta, vwz, x, v, w, rad, mass, hist, e_eff, g_eff, cdamp, mu, dt, friction, out):
    """Hertz–Mindlin contact of grain i with a wall (R* = r, m* = m) along the unit normal n
    (from the wall to the grain), overlap delta, wall velocity (0, 0, vwz); adds to out."""
    ri = rad[i]
    meff = mass[i]
    sqrd = math.sqrt(ri * delta)
    vr0 = v[i, 0]
    vr1 = v[i, 1]
    vr2 = v[i, 2] - vwz
    vn = vr0 * n0 + vr1 * n1 + vr2 * n2
    fn, root = _normal(delta, sqrd, meff, vn, e_eff, cdamp)
    out[0] += fn * n0
    out[1] += fn * n1
    out[2] += fn * n2
    if friction:
        wr0 = ri * w[i, 0]
        wr1 = ri * w[i, 1]
        wr2 = ri * w[i, 2]
        vt0 = vr0 - vn * n0 - (wr1 * n2 - wr2 * n1)
        vt1 = vr1 - vn * n1 - (wr2 * n0 - wr0 * n2)
        vt2 = vr2 - vn * n2 - (wr0 * n1 - wr1 * n0)
        s0, s1, s2, ft0, ft1, ft2 = _mindlin(
            hist[i, 0],
            hist[i, 1],
            hist[i, 2],
            n0,
            n1,
            n2,
            vt0,
            vt1,
            vt2,
            dt,
            8.0 * g_eff * sqrd,
            mu * fn,
            cdamp * math.sqrt(4.0 * g_eff / e_eff) * root,
        )
        hist[i, 0] = s0
        hist[i, 1] = s1
        hist[i, 2] = s2
        out[0] += ft0
        out[1] += ft1
        out[2] += ft2
        out[3] -= ri * (n1 * ft2 - n2 * ft1)
        out[4] -= ri * (n2 * ft0 - n0 * ft2)
        out[5] -= ri * (n0 * ft1 - n1 * ft0)


@nb.njit(**_opts, inline="always")
def _clear(hist, i, friction):
    if friction:
        hist[i, 0] = 0.0
        hist[i, 1] = 0.0
        hist[i, 2] = 0.0


@nb.njit(**_opts, inline="always")
def _wall_force(
    i, x, v, w, rad, mass, whist, chist, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, dt, friction, out
):
    """Force and torque of the floor (plane z = zf with a hole of radius rhole at (cx, cy)) and,
    when rcyl > 0, of a vertical cylinder of radius rcyl about the same axis (moving with the
    floor). Returns the floor overlap."""
    for q in range(6):
        out[q] = 0.0
    ri = rad[i]
    ex = x[i, 0] - cx
    ey = x[i, 1] - cy
    rxy2 = ex * ex + ey * ey
    if rcyl > 0.0:
        rxy = math.sqrt(rxy2)
        dc = rxy + ri - rcyl
        if dc > 0.0 and rxy > 0.0:
            _wall_contact(
                i,
                -ex / rxy,
                -ey / rxy,
                0.0,
                dc,
                vzf,
                x,
                v,
                w,
                rad,
                mass,
                chist,
                e_eff,
                g_eff,
                cdamp,
                mu,
                dt,
                friction,
                out,
            )
        else:
            _clear(chist, i, friction)
    dz = x[i, 2] - zf
    if dz >= ri or dz <= -ri:
        _clear(whist, i, friction)
        return 0.0
    n0 = 0.0
    n1 = 0.0
    dist = abs(dz)
    n2 = 1.0 if dz >= 0.0 else -1.0
    if rhole > 0.0 and rxy2 < rhole * rhole:
        rxy = math.sqrt(rxy2)
        gap = rhole - rxy
        dist = math.sqrt(gap * gap + dz * dz)
        if dist >= ri:
            _clear(whist, i, friction)
            return 0.0
        if rxy > 0.0:
            n0 = -ex / rxy * gap / dist
            n1 = -ey / rxy * gap / dist
        n2 = dz / dist
    delta = ri - dist
    _wall_contact(i, n0, n1, n2, delta, vzf, x, v, w, rad, mass, whist, e_eff, g_eff, cdamp, mu, dt, friction, out)
    return delta


@nb.njit(**_opts, inline="always")
def _kick(a, i, h, scale, f0, f1, f2):
    """a[i] += h · scale · f (a half kick of v with 1/m or of ω with 1/I); returns the new a[i]."""
    a0 = a[i, 0] + h * f0 * scale
    a1 = a[i, 1] + h * f1 * scale
    a2 = a[i, 2] + h * f2 * scale
    a[i, 0] = a0
    a[i, 1] = a1
    a[i, 2] = a2
    return a0, a1, a2


@nb.njit(**_opts, inline="always")
def _finish(
    i,
    im,
    keep,
    a,
    c,
    x,
    v,
    w,
    f,
    tq,
    rad,
    mass,
    inv_inertia,
    whist,
    chist,
    wf,
    dt,
    gz,
    zf,
    vzf,
    cx,
    cy,
    rhole,
    rcyl,
    e_eff,
    g_eff,
    cdamp,
    mu,
    friction,
):
    """Second half kick of grain i: its pair force a and torque −r_i c (``_pair_sum``, two
    3-tuples: a call with more than 30 arguments is not inlined by numba), the walls, gravity
    gz along z. Returns (kinetic energy, rotational part, floor overlap, force,
    torque); the force and torque are stored in f and tq only with ``keep`` (for a
    ``start_pass`` later). im = 1 / mass[i]."""
    h = 0.5 * dt
    a0, a1, a2 = a
    c0, c1, c2 = c
    ov = _wall_force(
        i, x, v, w, rad, mass, whist, chist, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, dt, friction, wf
    )
    f0 = a0 + wf[0]
    f1 = a1 + wf[1]
    f2 = a2 + wf[2] + mass[i] * gz
    v0, v1, v2 = _kick(v, i, h, im, f0, f1, f2)
    ke = 0.5 * mass[i] * (v0**2 + v1**2 + v2**2)
    ker = 0.0
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    if friction:
        ri = rad[i]
        b0 = wf[3] - ri * c0
        b1 = wf[4] - ri * c1
        b2 = wf[5] - ri * c2
        ii = inv_inertia[i]
        w0, w1, w2 = _kick(w, i, h, ii, b0, b1, b2)
        ker = 0.5 / ii * (w0**2 + w1**2 + w2**2)
        if keep:
            tq[i, 0] = b0
            tq[i, 1] = b1
            tq[i, 2] = b2
    if keep:
        f[i, 0] = f0
        f[i, 1] = f1
        f[i, 2] = f2
    return ke, ker, ov, f0, f1, f2, b0, b1, b2


@nb.njit(**_opts, inline="always")
def _start(i, im, f0, f1, f2, b0, b1, b2, x, v, w, inv_inertia, active, x0, dt, friction, lx, ly, zsink):
    """First half kick (force f, torque b) and drift of grain i (periodic wrap; below zsink it
    leaves and is parked at FAR_Z). Returns (squared displacement since the list was built, 1.0
    if it left). im = 1 / mass[i]."""
    h = 0.5 * dt
    v0 = v[i, 0] + h * f0 * im
    v1 = v[i, 1] + h * f1 * im
    v2 = v[i, 2] + h * f2 * im
    p0 = x[i, 0] + dt * v0
    p1 = x[i, 1] + dt * v1
    p2 = x[i, 2] + dt * v2
    if p0 >= lx:
        p0 -= lx
    elif p0 < 0.0:
        p0 += lx
    if p1 >= ly:
        p1 -= ly
    elif p1 < 0.0:
        p1 += ly
    x[i, 0] = p0
    x[i, 1] = p1
    x[i, 2] = p2
    if friction:
        ii = inv_inertia[i]
        w[i, 0] += h * b0 * ii
        w[i, 1] += h * b1 * ii
        w[i, 2] += h * b2 * ii
    if p2 < zsink:
        active[i] = 0
        x[i, 2] = FAR_Z
        v[i, 0] = 0.0
        v[i, 1] = 0.0
        v[i, 2] = 0.0
        return 0.0, 1.0
    v[i, 0] = v0
    v[i, 1] = v1
    v[i, 2] = v2
    e0 = min_image(p0 - x0[i, 0], lx)
    e1 = min_image(p1 - x0[i, 1], ly)
    e2 = p2 - x0[i, 2]
    return e0 * e0 + e1 * e1 + e2 * e2, 0.0


@nb.njit(parallel=True, **_sum_opts)
def advance(
    do_start,
    x,
    v,
    w,
    f,
    tq,
    rad,
    mass,
    inv_inertia,
    active,
    whist,
    chist,
    x0,
    first,
    firstc,
    rfirst,
    rcold,
    rinc,
    pf,
    cold_grain,
    dt,
    gz,
    zf,
    vzf,
    cx,
    cy,
    rhole,
    rcyl,
    e_eff,
    g_eff,
    cdamp,
    mu,
    friction,
    lx,
    ly,
    zsink,
    thread_out,
):
    """Grain by grain, after ``pair_forces``: the sum of its pairs, its second half kick
    (``_finish``) and, with ``do_start``, the next step's first half kick and drift (``_start``).

    thread_out[t] receives: 0 kinetic energy (translational + rotational) at the full step,
    1 largest squared displacement since the last rebuild, 2 grains that left, 3 largest
    overlap with the floor, 4 rotational kinetic energy.
    """
    nt = thread_out.shape[0]
    n = x.shape[0]
    for t in prange(nt):
        lo, hi = _chunk(t, nt, n)
        wf = np.empty(6)
        ke = 0.0
        ker = 0.0
        dmax = 0.0
        nexit = 0.0
        wov = 0.0
        for i in range(lo, hi):
            if active[i] == 0:
                continue
            a0, a1, a2, c0, c1, c2 = _pair_sum(i, first, firstc, rfirst, rcold, rinc, pf, cold_grain[i], friction)
            cold_grain[i] = 0
            im = 1.0 / mass[i]
            e, er, ov, f0, f1, f2, b0, b1, b2 = _finish(
                i,
                im,
                not do_start,
                (a0, a1, a2),
                (c0, c1, c2),
                x,
                v,
                w,
                f,
                tq,
                rad,
                mass,
                inv_inertia,
                whist,
                chist,
                wf,
                dt,
                gz,
                zf,
                vzf,
                cx,
                cy,
                rhole,
                rcyl,
                e_eff,
                g_eff,
                cdamp,
                mu,
                friction,
            )
            ke += e
            ker += er
            if ov > wov:
                wov = ov
            if do_start:
                dd, gone = _start(
                    i, im, f0, f1, f2, b0, b1, b2, x, v, w, inv_inertia, active, x0, dt, friction, lx, ly, zsink
                )
                nexit += gone
                if dd > dmax:
                    dmax = dd
        thread_out[t, 0] = ke + ker
        thread_out[t, 1] = dmax
        thread_out[t, 2] = nexit
        thread_out[t, 3] = wov
        thread_out[t, 4] = ker


@nb.njit(parallel=True, **_opts)
def start_pass(x, v, w, f, tq, mass, inv_inertia, active, x0, dt, friction, lx, ly, zsink, thread_out):
    """``_start`` of every active grain (the first step after a pass that only finished);
    thread_out[t] receives 1 largest squared displacement, 2 grains that left."""
    nt = thread_out.shape[0]
    n = x.shape[0]
    for t in prange(nt):
        lo, hi = _chunk(t, nt, n)
        dmax = 0.0
        nexit = 0.0
        for i in range(lo, hi):
            if active[i] == 0:
                continue
            dd, gone = _start(
                i,
                1.0 / mass[i],
                f[i, 0],
                f[i, 1],
                f[i, 2],
                tq[i, 0],
                tq[i, 1],
                tq[i, 2],
                x,
                v,
                w,
                inv_inertia,
                active,
                x0,
                dt,
                friction,
                lx,
                ly,
                zsink,
            )
            nexit += gone
            if dd > dmax:
                dmax = dd
        thread_out[t, 1] = dmax
        thread_out[t, 2] = nexit


@nb.njit(**_opts)
def bin_grains(x, active, lx, ly, zlo, cell, ncx, ncy, ncz, cell_start, cell_items):
    """Counting sort of the active grains into cells (z clamped to the grid)."""
    n = x.shape[0]
    ncell = ncx * ncy * ncz
    for c in range(ncell + 1):
        cell_start[c] = 0
    cid = np.empty(n, np.int64)
    for i in range(n):
        if active[i] == 0:
            cid[i] = -1
            continue
        ix = int(x[i, 0] / lx * ncx)
        iy = int(x[i, 1] / ly * ncy)
        iz = int((x[i, 2] - zlo) / cell)
        ix = min(max(ix, 0), ncx - 1)
        iy = min(max(iy, 0), ncy - 1)
        iz = min(max(iz, 0), ncz - 1)
        c = (iz * ncy + iy) * ncx + ix
        cid[i] = c
        cell_start[c + 1] += 1
    for c in range(ncell):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    for i in range(n):
        c = cid[i]
        if c >= 0:
            cell_items[fill[c]] = i
            fill[c] += 1
    return cid


@nb.njit(parallel=True, **_opts)
def build_neighbours(x, rad, cid, lx, ly, ncx, ncy, ncz, cell_start, cell_items, skin, rows, nn):
    """Half list in fixed-width rows: j > i within r_i + r_j + skin.

    Returns the largest row length found (rows longer than the width of ``rows`` are truncated
    and the caller rebuilds with a wider array); ``compress_neighbours`` packs the rows.
    """
    n = x.shape[0]
    maxn = rows.shape[1]
    longest = np.zeros(n, np.int64)
    for i in prange(n):
        c = cid[i]
        cnt = 0
        if c >= 0:
            ix = c % ncx
            iy = (c // ncx) % ncy
            iz = c // (ncx * ncy)
            for dz in range(-1, 2):
                jz = iz + dz
                if jz < 0 or jz >= ncz:
                    continue
                for dy in range(-1, 2):
                    jy = (iy + dy) % ncy
                    for dx in range(-1, 2):
                        jx = (ix + dx) % ncx
                        cc = (jz * ncy + jy) * ncx + jx
                        for q in range(cell_start[cc], cell_start[cc + 1]):
                            j = cell_items[q]
                            if j <= i:
                                continue
                            d0 = x[i, 0] - x[j, 0]
                            d1 = x[i, 1] - x[j, 1]
                            d2 = x[i, 2] - x[j, 2]
                            d0 = min_image(d0, lx)
                            d1 = min_image(d1, ly)
                            rc = rad[i] + rad[j] + skin
                            if d0 * d0 + d1 * d1 + d2 * d2 < rc * rc:
                                if cnt < maxn:
                                    rows[i, cnt] = j
                                cnt += 1
        nn[i] = min(cnt, maxn)
        longest[i] = cnt
    return longest.max()


@nb.njit(**_opts)
def compress_neighbours(rows, nn, x, rad, lx, ly, old_first, old_firstc, old_nbr, old_hist, friction):
    """The list of the rows ``rows[i, :nn[i]]`` in two parts: the pairs in contact now (hot,
    row i's at first[i]:first[i + 1]), then the others (cold, at firstc[i]:firstc[i + 1]);
    returns (first, firstc, nbr, pair_i, hist, hot_end). Each pair's history is copied from the
    old list where the pair was in it, else zero."""
    n = nn.shape[0]
    nhot = np.zeros(n, np.int64)
    for i in range(n):
        for c in range(nn[i]):
            j = rows[i, c]
            d0 = min_image(x[i, 0] - x[j, 0], lx)
            d1 = min_image(x[i, 1] - x[j, 1], ly)
            d2 = x[i, 2] - x[j, 2]
            rs = rad[i] + rad[j]
            if d0 * d0 + d1 * d1 + d2 * d2 < rs * rs:
                rows[i, c] = -1 - j  # marked hot
                nhot[i] += 1
    first = np.zeros(n + 1, np.int64)
    firstc = np.zeros(n + 1, np.int64)
    for i in range(n):
        first[i + 1] = first[i] + nhot[i]
    hot_end = first[n]
    firstc[0] = hot_end
    for i in range(n):
        firstc[i + 1] = firstc[i] + nn[i] - nhot[i]
    npair = firstc[n]
    nbr = np.empty(npair, np.int32)
    pair_i = np.empty(npair, np.int32)
    hist = np.zeros((3, npair if friction else 1))
    for i in range(n):
        kh = first[i]
        kc = firstc[i]
        for c in range(nn[i]):
            j = rows[i, c]
            if j < 0:
                j = -1 - j
                k = kh
                kh += 1
            else:
                k = kc
                kc += 1
            nbr[k] = j
            pair_i[k] = i
            if friction:
                for part in range(2):
                    fr = old_first if part == 0 else old_firstc
                    for ko in range(fr[i], fr[i + 1]):
                        if old_nbr[ko] == j:
                            hist[0, k] = old_hist[0, ko]
                            hist[1, k] = old_hist[1, ko]
                            hist[2, k] = old_hist[2, ko]
                            break
    return first, firstc, nbr, pair_i, hist, hot_end


@nb.njit(**_opts)
def incidence(nbr, hot_end, n):
    """(rfirst, rcold, rinc): rinc[rfirst[i]:rfirst[i + 1]] are the pairs k where grain i is
    the partner (nbr[k] = i; its force from pair k is −pf[0:3, k]), in increasing k, the hot
    ones (k < hot_end) before rcold[i]. A grain's own row is first[i]:first[i + 1] (hot) and
    firstc[i]:firstc[i + 1] (cold)."""
    nrev_hot = np.zeros(n, np.int64)
    nrev_cold = np.zeros(n, np.int64)
    for k in range(nbr.shape[0]):
        if k < hot_end:
            nrev_hot[nbr[k]] += 1
        else:
            nrev_cold[nbr[k]] += 1
    rfirst = np.zeros(n + 1, np.int64)
    rcold = np.zeros(n, np.int64)
    for i in range(n):
        rcold[i] = rfirst[i] + nrev_hot[i]
        rfirst[i + 1] = rcold[i] + nrev_cold[i]
    rinc = np.empty(rfirst[n], np.int32)
    fill_hot = rfirst[:-1].copy()
    fill_cold = rcold.copy()
    for k in range(nbr.shape[0]):  # in increasing k
        j = nbr[k]
        if k < hot_end:
            rinc[fill_hot[j]] = k
            fill_hot[j] += 1
        else:
            rinc[fill_cold[j]] = k
            fill_cold[j] += 1
    return rfirst, rcold, rinc


@nb.njit(**_opts)
def overlaps_any(p, r, x, rad, active, lx, ly, gap):
    """True if a sphere at p of radius r overlaps an active grain (with a margin ``gap``)."""
    n = x.shape[0]
    for j in range(n):
        if active[j] == 0:
            continue
        d0 = p[0] - x[j, 0]
        d1 = p[1] - x[j, 1]
        d2 = p[2] - x[j, 2]
        d0 = min_image(d0, lx)
        d1 = min_image(d1, ly)
        rr = r + rad[j] + gap
        if d0 * d0 + d1 * d1 + d2 * d2 < rr * rr:
            return True
    return False


@nb.njit(cache=True)
def random_fill(rad, lx, ly, z0, z1, fraction, seed):
    """Random sequential placement without overlap, filling from z0 upwards in slabs so that
    each slab holds ``fraction`` by volume (z1 only bounds the first slab's height)."""
    np.random.seed(seed)
    n = rad.shape[0]
    x = np.empty((n, 3))
    rmax = rad.max()
    cell = 2.0 * rmax
    ncx = max(1, int(lx / cell))
    ncy = max(1, int(ly / cell))
    slab_h = 4.0 * cell
    per_slab = max(1, int(fraction * lx * ly * slab_h / (4.0 / 3.0 * math.pi * rmax**3)))
    ncz = 4 * (n // per_slab + 2) + 4
    cap = 16
    grid = -np.ones((ncz, ncy, ncx, cap), np.int64)
    gcount = np.zeros((ncz, ncy, ncx), np.int64)
    placed = 0
    zbase = z0
    while placed < n:
        goal = min(n, placed + per_slab)
        tries = 0
        while placed < goal and tries < 200 * per_slab:
            tries += 1
            r = rad[placed]
            p0 = np.random.random() * lx
            p1 = np.random.random() * ly
            p2 = zbase + r + np.random.random() * (slab_h - 2 * r)
            ix = min(int(p0 / lx * ncx), ncx - 1)
            iy = min(int(p1 / ly * ncy), ncy - 1)
            iz = int((p2 - z0) / cell)
            ok = True
            for dz in range(-1, 2):
                jz = iz + dz
                if jz < 0 or jz >= ncz:
                    continue
                for dy in range(-1, 2):
                    jy = (iy + dy) % ncy
                    for dx in range(-1, 2):
                        jx = (ix + dx) % ncx
                        for q in range(gcount[jz, jy, jx]):
                            j = grid[jz, jy, jx, q]
                            d0 = p0 - x[j, 0]
                            d1 = p1 - x[j, 1]
                            d2 = p2 - x[j, 2]
                            d0 = min_image(d0, lx)
                            d1 = min_image(d1, ly)
                            rr = r + rad[j]
                            if d0 * d0 + d1 * d1 + d2 * d2 < rr * rr:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
                        break
                if not ok:
                    break
            if ok and gcount[iz, iy, ix] < cap:
                x[placed, 0] = p0
                x[placed, 1] = p1
                x[placed, 2] = p2
                grid[iz, iy, ix, gcount[iz, iy, ix]] = placed
                gcount[iz, iy, ix] += 1
                placed += 1
        zbase += slab_h
    return x
