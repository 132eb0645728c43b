"""The first pass's sequential loop, compiled by numba (imported only through kernels.py).

The paper's loop over the per-class stencil tables of :func:`cloudmatrix.sweep._class_tables`:
per metaball in processing order, the footprint and disc means, Eq. 3, then the coverage blend
over the footprint. Live stencil entries come first in each table row (footprint, then ring), so
the loops stop at the class's counts and never touch the padding.
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, nogil=True)
def sweep(matrix, order, centre, cls, off, w_fp, w_disc, raw_fp, n_fp, n_disc, trans, scatter,
          value):
    """Eq. 3 for every metaball of ``order``, in that order; ``matrix`` (flat) updated in place,
    I_p written to ``value`` (input order)."""
    for r in range(order.shape[0]):
        p = order[r]
        c = cls[p]
        base = centre[p]
        nf = n_fp[c]
        fp = 0.0
        disc = 0.0
        for k in range(nf):
            v = matrix[base + off[c, k]]
            fp += v * w_fp[c, k]
            disc += v * w_disc[c, k]
        for k in range(nf, n_disc[c]):
            disc += matrix[base + off[c, k]] * w_disc[c, k]
        got = fp * trans[p] + disc * scatter[p]
        for k in range(nf):
            e = base + off[c, k]
            matrix[e] += raw_fp[c, k] * (got - matrix[e])
        value[p] = got


@njit(cache=True, nogil=True)
def sweep_with_beam(matrix, beam, order, centre, cls, off, w_fp, w_disc, raw_fp, n_fp, n_disc,
                    trans, scatter, value, value_beam, arriving):
    """:func:`sweep` plus the unscattered beam in ``beam`` (Eq. 3 without its scattering term):
    D_p to ``value_beam`` and the light arriving at p (the footprint mean, I_{p-1}) to
    ``arriving``."""
    for r in range(order.shape[0]):
        p = order[r]
        c = cls[p]
        base = centre[p]
        nf = n_fp[c]
        fp = 0.0
        fp_beam = 0.0
        disc = 0.0
        for k in range(nf):
            e = base + off[c, k]
            v = matrix[e]
            fp += v * w_fp[c, k]
            fp_beam += beam[e] * w_fp[c, k]
            disc += v * w_disc[c, k]
        for k in range(nf, n_disc[c]):
            disc += matrix[base + off[c, k]] * w_disc[c, k]
        got = fp * trans[p] + disc * scatter[p]
        got_beam = fp_beam * trans[p]
        for k in range(nf):
            e = base + off[c, k]
            w = raw_fp[c, k]
            matrix[e] += w * (got - matrix[e])
            beam[e] += w * (got_beam - beam[e])
        value[p] = got
        value_beam[p] = got_beam
        arriving[p] = fp
