"""Numba kernels of the DEM (float64, parallel over ``numba.get_num_threads()`` threads).

Data layout: per-grain arrays of shape (N, 3) or (N,); a half neighbour list in compressed
rows (pair (i, j) with i < j is ``nbr[k]`` for k in ``first[i]:first[i + 1]``), with the
tangential displacement of each pair in ``hist[k]``, contiguous in the order a step reads them. Pair forces are accumulated thread-privately: thread t owns the rows
``chunk(t)`` of the list and writes both partners' forces into its own buffer ``fbuf[t]``;
grain i's force is summed from the buffers (and they are zeroed) when it is kicked.

One step of velocity Verlet is ``_start`` (half kick, drift) → pair forces (``_row``) →
``_finish`` (sum forces, walls, gravity, half kick). ``step`` does the pair forces of a step,
its ``_finish`` and the next step's ``_start`` in one pass over memory, grain by grain.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba import prange

_opts = dict(cache=True, fastmath=True, nogil=True, boundscheck=False)

FAR_Z = -1.0e3  # where grains that left through the hole wait for reinsertion [m]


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
def _mindlin(hist, row, n0, n1, n2, vt0, vt1, vt2, dt, kt, flim, gt):
    """Mindlin tangential force of one contact, updating its displacement ξ = hist[row].

    ξ is rotated into the current tangent plane (magnitude kept), then ξ += v_t dt; the force is
    −k_t ξ − gt v_t (gt = cdamp √(k_t m*)), or, past the Coulomb limit μ F_n (``flim``), ξ is
    cut back so that k_t |ξ| = μ F_n and the dashpot is dropped (LIGGGHTS ``tangential
    history``). The limit is tested on squares: a sticking contact takes no square root here.
    """
    s0 = hist[row, 0]  # indexed in place: a view of the row would cost two reference counts
    s1 = hist[row, 1]
    s2 = hist[row, 2]
    smag2 = s0 * s0 + s1 * s1 + s2 * s2
    if smag2 > 0.0:
        sdn = s0 * n0 + s1 * n1 + s2 * n2
        s0 -= sdn * n0
        s1 -= sdn * n1
        s2 -= sdn * n2
        pm2 = s0 * s0 + s1 * s1 + s2 * s2
        if pm2 > 0.0:
            sc = math.sqrt(smag2 / pm2)
            s0 *= sc
            s1 *= sc
            s2 *= sc
    s0 += vt0 * dt
    s1 += vt1 * dt
    s2 += vt2 * dt
    q2 = s0 * s0 + s1 * s1 + s2 * s2
    if kt * kt * q2 > flim * flim:
        sc = flim / (kt * math.sqrt(q2))
        s0 *= sc
        s1 *= sc
        s2 *= sc
        ft0 = -kt * s0
        ft1 = -kt * s1
        ft2 = -kt * s2
    else:
        ft0 = -kt * s0 - gt * vt0
        ft1 = -kt * s1 - gt * vt1
        ft2 = -kt * s2 - gt * vt2
    hist[row, 0] = s0
    hist[row, 1] = s1
    hist[row, 2] = s2
    return ft0, ft1, ft2


@nb.njit(**_opts, inline="always")
def _normal(delta, sqrd, meff, vn, e_eff, cdamp):
    """Hertz normal force with restitution damping, clipped at 0, and √(S_n m*) (S_n = 2 E* √(R* δ),
    sqrd = √(R* δ)): F_n = (2/3) S_n δ − cdamp √(S_n m*) v_n."""
    sn = 2.0 * e_eff * sqrd
    root = math.sqrt(sn * meff)
    fn = (2.0 / 3.0) * sn * delta - cdamp * root * vn
    if fn < 0.0:
        fn = 0.0
    return fn, root


@nb.njit(**_opts, inline="always")
def _row(i, t, x, v, w, rad, mass, first, nbr, hist, fbuf, lx, ly, e_eff, g_eff, cdamp, mu, dt, friction):
    """Hertz–Mindlin forces of the pairs in row i of the list: the partners' parts go into
    fbuf[t] (force in 0:3, torque in 3:6), grain i's part is returned (force, torque).

    Normal: F = (4/3) E* √R* δ^{3/2} + cdamp √(S_n m*) (−v_n), S_n = 2 E* √(R* δ), clipped at 0.
    Tangential (``friction``): ξ rotated into the tangent plane (magnitude kept), ξ += v_t dt,
    F_t = −k_t ξ − cdamp √(k_t m*) v_t with k_t = 8 G* √(R* δ); if k_t |ξ| > μ F_n the
    spring is cut back to μ F_n and the dashpot dropped (LIGGGHTS ``tangential history``).
    cdamp = −2 √(5/6) β ≥ 0.
    """
    xi0 = x[i, 0]
    xi1 = x[i, 1]
    xi2 = x[i, 2]
    ri = rad[i]
    mi = mass[i]
    fi0 = 0.0
    fi1 = 0.0
    fi2 = 0.0
    ti0 = 0.0
    ti1 = 0.0
    ti2 = 0.0
    for k in range(first[i], first[i + 1]):
        j = nbr[k]
        d0 = xi0 - x[j, 0]
        d1 = xi1 - x[j, 1]
        d2 = xi2 - x[j, 2]
        d0 = min_image(d0, lx)
        d1 = min_image(d1, ly)
        rj = rad[j]
        rs = ri + rj
        r2 = d0 * d0 + d1 * d1 + d2 * d2
        if r2 >= rs * rs:
            if friction:
                hist[k, 0] = 0.0
                hist[k, 1] = 0.0
                hist[k, 2] = 0.0
            continue
        r = math.sqrt(r2)
        rinv = 1.0 / r
        n0 = d0 * rinv
        n1 = d1 * rinv
        n2 = d2 * rinv
        delta = rs - r
        mj = mass[j]
        ms = mi + mj
        q = 1.0 / (ms * rs)  # one division for m* = mi mj / ms and R* = ri rj / rs
        meff = mi * mj * rs * q
        reff = ri * rj * ms * q
        sqrd = math.sqrt(reff * delta)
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
            # √(k_t m*) = √(4 G*/E*) √(S_n m*)
            ft0, ft1, ft2 = _mindlin(hist, k, n0, n1, n2, vt0, vt1, vt2, dt, 8.0 * g_eff * sqrd, mu * fn,
                                     cdamp * math.sqrt(4.0 * g_eff / e_eff) * root)
            f0 += ft0
            f1 += ft1
            f2 += ft2
            # torque: τ_i = −r_i n × F_t, τ_j = −r_j n × F_t
            c0 = n1 * ft2 - n2 * ft1
            c1 = n2 * ft0 - n0 * ft2
            c2 = n0 * ft1 - n1 * ft0
            ti0 -= ri * c0
            ti1 -= ri * c1
            ti2 -= ri * c2
            fbuf[t, j, 3] -= rj * c0
            fbuf[t, j, 4] -= rj * c1
            fbuf[t, j, 5] -= rj * c2
        fi0 += f0
        fi1 += f1
        fi2 += f2
        fbuf[t, j, 0] -= f0
        fbuf[t, j, 1] -= f1
        fbuf[t, j, 2] -= f2
    return fi0, fi1, fi2, ti0, ti1, ti2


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
        ft0, ft1, ft2 = _mindlin(hist, i, n0, n1, n2, vt0, vt1, vt2, dt, 8.0 * g_eff * sqrd, mu * fn,
                                 cdamp * math.sqrt(4.0 * g_eff / e_eff) * root)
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
def _wall_force(i, x, v, w, rad, mass, whist, chist, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, dt, friction, out):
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
            _wall_contact(i, -ex / rxy, -ey / rxy, 0.0, dc, vzf, x, v, w, rad, mass, chist, e_eff, g_eff, cdamp, mu, dt, friction, out)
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
def _take(fbuf, i, s_lo, s_hi, c):
    """The sum over threads s_lo..s_hi − 1 of fbuf[s, i, c:c + 3], zeroing them."""
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    for s in range(s_lo, s_hi):
        a0 += fbuf[s, i, c]
        a1 += fbuf[s, i, c + 1]
        a2 += fbuf[s, i, c + 2]
        fbuf[s, i, c] = 0.0
        fbuf[s, i, c + 1] = 0.0
        fbuf[s, i, c + 2] = 0.0
    return a0, a1, a2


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
def _finish(i, im, s_lo, s_hi, keep, x, v, w, f, tq, rad, mass, inv_inertia, whist, chist, fbuf, wf,
            dt, gz, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, friction):
    """Second half kick of grain i: its pair force and torque (the sum of fbuf[s_lo:s_hi], which
    are zeroed), the walls, gravity gz along z. Returns (kinetic energy, rotational part, floor
    overlap, force, torque); the force and torque are stored in f and tq only with ``keep``
    (for a ``start_pass`` later). im = 1 / mass[i]."""
    h = 0.5 * dt
    a0, a1, a2 = _take(fbuf, i, s_lo, s_hi, 0)
    ov = _wall_force(i, x, v, w, rad, mass, whist, chist, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, dt, friction, wf)
    f0 = a0 + wf[0]
    f1 = a1 + wf[1]
    f2 = a2 + wf[2] + mass[i] * gz
    v0, v1, v2 = _kick(v, i, h, im, f0, f1, f2)
    ke = 0.5 * mass[i] * (v0 ** 2 + v1 ** 2 + v2 ** 2)
    ker = 0.0
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    if friction:
        b0, b1, b2 = _take(fbuf, i, s_lo, s_hi, 3)
        b0 += wf[3]
        b1 += wf[4]
        b2 += wf[5]
        ii = inv_inertia[i]
        w0, w1, w2 = _kick(w, i, h, ii, b0, b1, b2)
        ker = 0.5 / ii * (w0 ** 2 + w1 ** 2 + w2 ** 2)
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


@nb.njit(parallel=True, **_opts)
def step(
    do_start,
    x, v, w, f, tq, rad, mass, inv_inertia, active, whist, chist, fbuf, x0, first, nbr, hist, deferred_mark, deferred,
    dt, gz, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, friction,
    lx, ly, zsink, thread_out,
):
    """One pass over the grains: the pair forces of row i, then, as soon as grain i's force is
    complete, its second half kick (``_finish``) and, with ``do_start``, the next step's first
    half kick and drift (``_start``).

    Row i holds only partners j > i, so once thread t has done row i, grain i has all its pair
    forces in fbuf[t] and no later row of t reads it, unless it is a partner in a row of another
    thread: those grains (``deferred``, listed at the rebuild) are finished in a second pass
    after every thread is done.

    thread_out[t] receives: 0 kinetic energy (translational + rotational) at the full step,
    1 largest squared displacement since the last rebuild, 2 grains that left, 3 largest
    overlap with the floor, 4 rotational kinetic energy.
    """
    nt = fbuf.shape[0]
    n = x.shape[0]
    nd = deferred.shape[0]
    for t in prange(nt):
        lo, hi = _chunk(t, nt, n)
        wf = np.empty(6)
        ke = 0.0
        ker = 0.0
        dmax = 0.0
        nexit = 0.0
        wov = 0.0
        for i in range(lo, hi):
            fi0, fi1, fi2, ti0, ti1, ti2 = _row(i, t, x, v, w, rad, mass, first, nbr, hist, fbuf, lx, ly,
                                                e_eff, g_eff, cdamp, mu, dt, friction)
            fbuf[t, i, 0] += fi0
            fbuf[t, i, 1] += fi1
            fbuf[t, i, 2] += fi2
            if friction:
                fbuf[t, i, 3] += ti0
                fbuf[t, i, 4] += ti1
                fbuf[t, i, 5] += ti2
            if active[i] == 0 or deferred_mark[i]:
                continue
            im = 1.0 / mass[i]
            e, er, ov, f0, f1, f2, b0, b1, b2 = _finish(
                i, im, t, t + 1, not do_start, x, v, w, f, tq, rad, mass, inv_inertia, whist, chist, fbuf, wf,
                                dt, gz, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, friction)
            ke += e
            ker += er
            if ov > wov:
                wov = ov
            if do_start:
                dd, gone = _start(i, im, f0, f1, f2, b0, b1, b2, x, v, w, inv_inertia, active, x0, dt, friction, lx, ly, zsink)
                nexit += gone
                if dd > dmax:
                    dmax = dd
        thread_out[t, 0] = ke + ker
        thread_out[t, 1] = dmax
        thread_out[t, 2] = nexit
        thread_out[t, 3] = wov
        thread_out[t, 4] = ker
    if nd == 0:
        return
    for t in prange(nt):
        lo, hi = _chunk(t, nt, nd)
        wf = np.empty(6)
        for q in range(lo, hi):
            i = deferred[q]
            if active[i] == 0:
                continue
            im = 1.0 / mass[i]
            e, er, ov, f0, f1, f2, b0, b1, b2 = _finish(
                i, im, 0, nt, not do_start, x, v, w, f, tq, rad, mass, inv_inertia, whist, chist, fbuf, wf,
                                dt, gz, zf, vzf, cx, cy, rhole, rcyl, e_eff, g_eff, cdamp, mu, friction)
            thread_out[t, 0] += e + er
            thread_out[t, 4] += er
            if ov > thread_out[t, 3]:
                thread_out[t, 3] = ov
            if do_start:
                dd, gone = _start(i, im, f0, f1, f2, b0, b1, b2, x, v, w, inv_inertia, active, x0, dt, friction, lx, ly, zsink)
                thread_out[t, 2] += gone
                if dd > thread_out[t, 1]:
                    thread_out[t, 1] = dd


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
            dd, gone = _start(i, 1.0 / mass[i], f[i, 0], f[i, 1], f[i, 2], tq[i, 0], tq[i, 1], tq[i, 2], x, v, w,
                              inv_inertia, active, x0, dt, friction, lx, ly, zsink)
            nexit += gone
            if dd > dmax:
                dmax = dd
        thread_out[t, 1] = dmax
        thread_out[t, 2] = nexit


@nb.njit(**_opts)
def cross_thread_partners(first, nbr, nt):
    """The grains that are a partner in a row owned by another thread: (a mark per grain, their
    indices). ``step`` finishes them after all threads are done."""
    n = first.shape[0] - 1
    mark = np.zeros(n, np.uint8)
    for t in range(nt):
        lo, hi = _chunk(t, nt, n)
        for i in range(lo, hi):
            for k in range(first[i], first[i + 1]):
                j = nbr[k]
                if j >= hi:
                    mark[j] = 1
    return mark, np.flatnonzero(mark).astype(np.int64)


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


@nb.njit(parallel=True, **_opts)
def compress_neighbours(rows, nn, old_first, old_nbr, old_hist, friction):
    """(first, nbr, hist) of the rows ``rows[i, :nn[i]]``; each pair's history is copied from
    the old list (old_first, old_nbr, old_hist) where the pair was in it, else zero."""
    n = nn.shape[0]
    first = np.zeros(n + 1, np.int64)
    for i in range(n):
        first[i + 1] = first[i] + nn[i]
    nbr = np.empty(first[n], np.int32)
    hist = np.zeros((first[n] if friction else 1, 3))
    for i in prange(n):
        k0 = first[i]
        for c in range(nn[i]):
            j = rows[i, c]
            nbr[k0 + c] = j
            if friction:
                for k in range(old_first[i], old_first[i + 1]):
                    if old_nbr[k] == j:
                        hist[k0 + c, 0] = old_hist[k, 0]
                        hist[k0 + c, 1] = old_hist[k, 1]
                        hist[k0 + c, 2] = old_hist[k, 2]
                        break
    return first, nbr, hist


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
