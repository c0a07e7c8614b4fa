r"""Fused CPU kernels of :class:`~safeplatoon.safety.layer.CBFLayer` for float64 CPU calls
(rollouts, evaluation, PPO updates): the right-hand sides of all ``B x m`` safety QPs in two passes
over the inputs, and the spreading of the solved QPs' solutions back to all QPs.

The maths is not written here: every term is one of the elementwise functions of :mod:`.cbf`
(``h``, ``L_f``, ``L_g``, the row right-hand sides, full braking), compiled by numba from the very
function objects the tensor path calls (see :mod:`.cbf` for why that gives the same numbers to the
last bit). What the kernels add is the loop structure: the input checks, the slot selection, the
padding, the clamps of the exact relaxation and the packing of the hard QPs. The three sums
``sum_c K_hc x_c`` of the HDV rows are left to the caller, which runs the very ``torch.bmm`` calls
of the tensor path between :func:`cav_terms` and :func:`hdv_rows` (torch hands them to BLAS for
large batches, whose rounding only the same call reproduces).

The CAV rows come from the layer's CAV barrier: the paper's (:class:`.cbf.PaperBarrier`) is
evaluated inside :func:`cav_terms`; any other barrier's rows ``(h_j, L_f h_j, L_g h_j)`` are
handed in as arrays to :func:`cav_terms_given`, the same kernel compiled for given rows.

Only the *hard* QPs -- a negative right-hand side -- are kept for the solver: with ``p = 0`` the
unconstrained minimum ``w = 0`` satisfies the others, and :func:`expand_solution` gives them the
solver's answer for that case (``-0.0``).

numba keys a cached kernel on its own source file and code, not on the functions it inlines, so
:func:`cav_terms` and :func:`hdv_rows` close over :data:`MATHS_STAMP` (a hash of the sources of
:mod:`.cbf` and :mod:`safeplatoon.loop.metrics`), which numba does key on: editing the maths recompiles
them instead of running a stale cache.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numba import njit

from ..loop import metrics
from . import cbf

_JIT = {"cache": True, "error_model": "numpy"}

BAD_VALUE = -1
"""Return code of :func:`cav_terms`: some input is NaN / inf, or a bound is negative."""

_SOURCES = b"".join(Path(m.__file__).read_bytes() for m in (cbf, metrics) if m.__file__)
MATHS_STAMP = int(hashlib.sha256(_SOURCES).hexdigest()[:15], 16)
"""Hash of the sources of the maths the kernels inline (cache key, see module doc)."""

_INLINE = {"inline": "always", "error_model": "numpy"}  # compiled into the kernels only
_h = njit(**_INLINE)(cbf.h)
_lf_h = njit(**_INLINE)(cbf.lf_h)
_lf_hdv = njit(**_INLINE)(cbf.lf_hdv)
_lg_cav = njit(**_INLINE)(cbf.lg_cav)
_h_suf = njit(**_INLINE)(cbf.h_suf)
_lf_suf = njit(**_INLINE)(cbf.lf_suf)
_lie = njit(**_INLINE)(cbf.lie)
_cbf_rhs = njit(**_INLINE)(cbf.cbf_rhs)
_full_braking = njit(**_INLINE)(cbf.full_braking)


def _cav_kernel(stamp: int, given: bool) -> Callable[..., int]:
    """Build :func:`cav_terms` (``given = False``: the paper's barrier) or :func:`cav_terms_given`
    (another barrier's rows), closing over ``stamp`` (module doc) and ``given`` (a compile-time
    constant for numba, so neither kernel carries the other's branch)."""

    @njit(**_JIT)
    def cav_terms(
        s: np.ndarray,
        v: np.ndarray,
        vp: np.ndarray,
        a: np.ndarray,
        u_nom: np.ndarray,
        bound: np.ndarray,
        e_ext: np.ndarray,
        use_e: bool,
        g_cav: np.ndarray,
        cav_slot: np.ndarray,
        cav_okf: np.ndarray,
        cav_is_ego: np.ndarray,
        tau: float,
        given_rows: np.ndarray,
        a_min: float,
        a_max: float,
        penalty: bool,
        a_c: np.ndarray,
        h_c: np.ndarray,
        lf_c: np.ndarray,
        u_hat: np.ndarray,
        rows: np.ndarray,
        delta: np.ndarray,
    ) -> int:
        """The CAV part of every QP, after checking every input element.

        Inputs ``s, v, vp, a (B, m, W)`` (window views and predictions), ``u_nom, bound (B, m)``,
        ``e_ext (B, m, NH)`` (checked when ``use_e``), per-QP gains ``g_cav (m, NC)``, the structure
        (``cav_okf``: 1.0 / 0.0 for real / padded CAVs). The CAV rows are those of the paper's
        barrier (:func:`.cbf.lg_cav`; ``given_rows`` unused) unless ``given``: then ``given_rows`` is
        ``(3, B, m, NC)``, another barrier's :class:`~.cbf.CAVRows` ``h, L_f h, L_g h`` at the QPs'
        CAV slots (``h`` and ``L_f h`` 0 where padded; ``L_g h < 0``). Writes
        ``a_c`` (``a`` at the QPs' CAV slots), the paper's ``h_c`` and ``lf_c`` (``L_f h``, for the
        HDV rows) and ``u_hat`` ``(B, m, NC)``, the right-hand sides of the up | lo | cav rows
        ``rows (B m, 3 NC)`` (padded rows 1) and the exact relaxation ``delta (B, m)``; returns 0,
        or :data:`BAD_VALUE` (writing nothing) if an input is not finite or a bound is negative.
        """
        _ = stamp  # a closure value: part of numba's cache key (module doc)
        B, m, W = s.shape
        NC = cav_slot.shape[1]
        NH = e_ext.shape[2]
        lg0 = _lg_cav(tau)
        for b in range(B):
            for k in range(m):
                if not (np.isfinite(u_nom[b, k]) and np.isfinite(bound[b, k])) or bound[b, k] < 0.0:
                    return BAD_VALUE
                for j in range(W):
                    if not (np.isfinite(s[b, k, j]) and np.isfinite(v[b, k, j]) and np.isfinite(vp[b, k, j])
                            and np.isfinite(a[b, k, j])):
                        return BAD_VALUE
                if use_e:
                    for h in range(NH):
                        if not np.isfinite(e_ext[b, k, h]):
                            return BAD_VALUE
        for b in range(B):
            for k in range(m):
                i = b * m + k
                dmax = -np.inf
                for c in range(NC):
                    sl = cav_slot[k, c]
                    ok = cav_okf[k, c]
                    a_c[b, k, c] = a[b, k, sl]
                    u = (u_nom[b, k] if cav_is_ego[k, c] else a[b, k, sl]) * ok
                    hc = _h(s[b, k, sl], v[b, k, sl], tau) * ok
                    lf = _lf_h(vp[b, k, sl], v[b, k, sl]) * ok
                    h_c[b, k, c] = hc
                    lf_c[b, k, c] = lf
                    u_hat[b, k, c] = u
                    if given:
                        hr = given_rows[0, b, k, c]  # (0 where padded, as given)
                        lfr = given_rows[1, b, k, c]
                        lg = given_rows[2, b, k, c]
                    else:
                        hr, lfr, lg = hc, lf, lg0
                    r0 = _cbf_rhs(_lie(lfr, lg, u), g_cav[k, c], hr)
                    br = _full_braking(lg, u, a_min)
                    dm = br - r0
                    if dm < 0.0:
                        dm = 0.0
                    dm = dm * ok
                    if dm > dmax:
                        dmax = dm
                    if ok != 0.0:
                        rows[i, c] = a_max - u
                        rows[i, NC + c] = u - a_min
                        rows[i, 2 * NC + c] = r0 if (penalty or r0 >= br) else br
                    else:
                        rows[i, c] = 1.0
                        rows[i, NC + c] = 1.0
                        rows[i, 2 * NC + c] = 1.0
                delta[b, k] = dmax
        return 0

    return cav_terms


def _hdv_kernel(stamp: int) -> Callable[..., int]:
    """Build :func:`hdv_rows`, closing over ``stamp`` (module doc)."""

    @njit(**_JIT)
    def hdv_rows(
        s: np.ndarray,
        v: np.ndarray,
        vp: np.ndarray,
        a: np.ndarray,
        e_ext: np.ndarray,
        use_e: bool,
        g_hdv: np.ndarray,
        hdv_slot: np.ndarray,
        hdv_okf: np.ndarray,
        kh: np.ndarray,
        kl: np.ndarray,
        ku: np.ndarray,
        tau: float,
        lg_gain: float,
        rows: np.ndarray,
        h_suf: np.ndarray,
        lf_suf: np.ndarray,
        rhs: np.ndarray,
        hard: np.ndarray,
    ) -> int:
        """The HDV rows of every QP and the packing of the hard QPs.

        ``kh, kl, ku (m, B, NH)`` are ``sum_c K_hc h_c``, ``sum_c K_hc lf_c``, ``sum_c K_hc u_hat_c``;
        ``lg_gain`` is :func:`.cbf.lg_suf_gain`; the HDV margin is ``e_ext (B, m, NH)`` when
        ``use_e``, else 0. Writes ``h_suf`` and ``lf_suf = L_f h_suf`` ``(B, m, NH)``; the full
        right-hand sides (``rows`` of :func:`cav_terms`, then the HDV rows, padded rows 1) of the QPs
        with a negative entry go to ``rhs[:n]``, their flat QP numbers ``b m + k`` to ``hard[:n]``;
        returns ``n``.
        """
        _ = stamp  # a closure value: part of numba's cache key (module doc)
        B, m, _ = s.shape
        NH = hdv_slot.shape[1]
        nr = rows.shape[1]
        nc = nr + NH
        row = np.empty(nc)
        n = 0
        for b in range(B):
            for k in range(m):
                i = b * m + k
                for j in range(nr):
                    row[j] = rows[i, j]
                for h in range(NH):
                    sl = hdv_slot[k, h]
                    ok = hdv_okf[k, h]
                    hi = _h(s[b, k, sl], v[b, k, sl], tau)
                    lfi = _lf_hdv(_lf_h(vp[b, k, sl], v[b, k, sl]), a[b, k, sl], tau)
                    hs = _h_suf(hi, kh[k, b, h]) * ok
                    lfs = _lf_suf(lfi, kl[k, b, h])
                    h_suf[b, k, h] = hs
                    lf_suf[b, k, h] = lfs
                    if ok == 0.0:
                        row[nr + h] = 1.0
                        continue
                    r = _cbf_rhs(_lie(lfs, lg_gain, ku[k, b, h]), g_hdv[k, h], hs)  # (x ok = x: ok is 1)
                    if use_e:
                        r = r - e_ext[b, k, h]
                    row[nr + h] = r
                neg = False
                for j in range(nc):
                    if row[j] < 0.0:
                        neg = True
                if neg:
                    for j in range(nc):
                        rhs[n, j] = row[j]
                    hard[n] = i
                    n += 1
        return n

    return hdv_rows


cav_terms = _cav_kernel(MATHS_STAMP, False)
cav_terms_given = _cav_kernel(MATHS_STAMP, True)
hdv_rows = _hdv_kernel(MATHS_STAMP)


@njit(**_JIT)
def expand_solution(
    w_hard: np.ndarray,
    hard: np.ndarray,
    ego_pos: np.ndarray,
    sig0: int,
    hdv_okf: np.ndarray,
    del0: int,
    cav_okf: np.ndarray,
    penalty: bool,
    w: np.ndarray,
    u_safe: np.ndarray,
    slack: np.ndarray,
    delta: np.ndarray,
) -> None:
    """Every QP's solution from the hard ones': ``w (B, m, nz)`` is ``w_hard[r]`` for QP
    ``hard[r]`` and ``-0.0`` (the solver's ``w = 0``) elsewhere; ``u_safe (B, m)`` its ego entry;
    ``slack (B, m)`` = ``(w[..., sig].clamp_min(0) * hdv_ok).amax(2)`` (0 without HDVs) and, when
    ``penalty``, ``delta (B, m)`` the same over the relaxation variables and real CAVs."""
    B, m, nz = w.shape
    NC = cav_okf.shape[1]
    NH = hdv_okf.shape[1]
    for b in range(B):
        for k in range(m):
            for j in range(nz):
                w[b, k, j] = -0.0
    for r in range(hard.shape[0]):
        b = hard[r] // m
        k = hard[r] % m
        for j in range(nz):
            w[b, k, j] = w_hard[r, j]
    for b in range(B):
        for k in range(m):
            u_safe[b, k] = w[b, k, ego_pos[k]]
            best = 0.0
            if NH:
                best = -np.inf
                for h in range(NH):
                    y = w[b, k, sig0 + h]
                    if y < 0.0:
                        y = 0.0
                    y = y * hdv_okf[k, h]
                    if y > best:
                        best = y
            slack[b, k] = best
            if penalty:
                best = -np.inf
                for c in range(NC):
                    y = w[b, k, del0 + c]
                    if y < 0.0:
                        y = 0.0
                    y = y * cav_okf[k, c]
                    if y > best:
                        best = y
                delta[b, k] = best
