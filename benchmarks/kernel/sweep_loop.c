/* The recording-matrix sweep (Eq. 3) as a plain sequential loop, for measuring only: what a
   compiled kernel would cost against the NumPy fast path (benchmarks/compiled_kernel.py).
   Same stencil tables and order as cloudmatrix.sweep.FastPlan, so the results must agree. */
#include <stdint.h>

void sweep(double *work, const int64_t *order, int64_t n, const int64_t *centre,
           const int64_t *cls, const int64_t *off, const double *w_fp, const double *w_disc,
           const double *raw_fp, const int64_t *n_fp, const int64_t *n_disc, int64_t width,
           const double *trans, const double *scatter, double *value)
{
    for (int64_t r = 0; r < n; ++r) {
        int64_t p = order[r], c = cls[p], base = centre[p];
        const int64_t *o = off + c * width;
        const double *wf = w_fp + c * width, *wd = w_disc + c * width, *raw = raw_fp + c * width;
        double fp = 0.0, disc = 0.0;
        for (int64_t k = 0; k < n_disc[c]; ++k) {
            double v = work[base + o[k]];
            fp += v * wf[k];
            disc += v * wd[k];
        }
        double got = fp * trans[p] + disc * scatter[p];
        for (int64_t k = 0; k < n_fp[c]; ++k) {
            double *e = work + base + o[k];
            *e += raw[k] * (got - *e);
        }
        value[p] = got;
    }
}
