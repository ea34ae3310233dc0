/*
 * sim._squeeze: period map of the squeeze-film Reynolds solver (the C kernel).
 *
 * One entry point, period_map(), doing exactly the arithmetic of sim/squeeze_ref.py
 * (period_map there is the executable specification; read its docstring for the scheme):
 * nondimensional isothermal Reynolds equation in Q = P^2,
 *     (P H)_tau = A(H) Q,   P = sqrt(Q),   Q = 1 on both radial edges, periodic in theta,
 * conservative vertex-centred finite volumes in space, Crank-Nicolson in time, each step solved
 * by Newton on sqrt(Q) with an approximately factorised ADI correction (tridiagonal solves in
 * rho, periodic tridiagonal solves in theta), iterated until the step residual is small. The
 * Newton diagonal is frozen at the step's first iterate, so each ADI shift's two tridiagonal
 * factorisations are made once per step and reused by the later corrections of the cycle.
 *
 * Python validates every input (sim/squeeze.py); this file only re-checks array sizes.
 * The GIL is released while the kernel runs.
 *
 * Array layout: unknowns are (ni, nth) C-order with ni = M - 1 interior radial nodes,
 * radial face coefficients (M, nth); face f lies between nodes f and f + 1.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stdlib.h>
#include <string.h>

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

#define STATUS_OK 0
#define STATUS_INNER_NOT_CONVERGED 1
#define STATUS_NONPOSITIVE 2
#define STATUS_NOMEM 3
#define MAX_SHIFTS 32
/* the frozen Newton diagonal is refreshed (and the factorisations redone) once the corrections
 * since it was taken add up to this relative change of Q (sum of max|delta| / min Q): a step
 * that starts far from its solution (early periods, closure ~0.9) would converge slowly on a
 * stale diagonal */
#ifndef CHORD_DRIFT
#define CHORD_DRIFT 1e-2
#endif

typedef struct {
    int M, ni, nth, nsteps;
    double sigma, dtheta, dphi;
    double af_re, af_im, ab_re, ab_im;
    const double *rho, *r_node, *r_face;
} problem;

typedef struct {
    int status;
    long inner_total;
    int inner_peak;
    double inner_res;
} stats;

/* Work space: one malloc, carved into arrays. */
typedef struct {
    double *g, *wr, *wt, *bn_re, *bn_im, *bf_re, *bf_im, *wn, *wf, *wf1;
    double *hn, *h1, *cr, *ct, *cr1, *ct1;
    double *p, *pn, *qn, *qprev, *cst, *res, *d, *y, *delta, *op, *flux;
    double *lo_r, *up_r, *di_r, *dth;  /* dth: the theta diagonal without D, (ct_j + ct_j-1)/2 dt */
    double *lo_t, *up_t, *di_t, *rat_r, *u_t, *rat_t, *x_t, *rhs_t;
    /* the step's factorisations, one per ADI shift (D is frozen through a step's corrections,
     * so each shift's two factorisations are made once per step and reused by the cycle):
     * radial Thomas cp and 1/pivot, theta periodic Thomas cp, 1/pivot, the second solution v
     * and the closing denominator of each row */
    double *f_cp_r, *f_inv_r, *f_cp_t, *f_inv_t, *f_v_t, *f_den_t;
    double *block;
} work;

static int work_alloc(work *w, const problem *pb)
{
    size_t ni = (size_t)pb->ni, M = (size_t)pb->M, nth = (size_t)pb->nth;
    size_t a = ni * nth, f = M * nth;
    size_t total = ni + M + ni + 7 * nth + 2 * a + 2 * f + 2 * a   /* geometry, levels */
                   + 11 * a + f                                    /* step arrays */
                   + 4 * a + 7 * a + nth                           /* solver */
                   + (size_t)MAX_SHIFTS * (5 * a + ni);            /* factorisations */
    double *b = (double *)malloc(total * sizeof(double));
    if (b == NULL) return -1;
    w->block = b;
#define TAKE(ptr, n) do { (ptr) = b; b += (n); } while (0)
    TAKE(w->g, ni); TAKE(w->wr, M); TAKE(w->wt, ni);
    TAKE(w->bn_re, nth); TAKE(w->bn_im, nth); TAKE(w->bf_re, nth); TAKE(w->bf_im, nth);
    TAKE(w->wn, nth); TAKE(w->wf, nth); TAKE(w->wf1, nth);
    TAKE(w->hn, a); TAKE(w->h1, a); TAKE(w->cr, f); TAKE(w->cr1, f);
    TAKE(w->ct, a); TAKE(w->ct1, a);
    TAKE(w->p, a); TAKE(w->pn, a); TAKE(w->qn, a); TAKE(w->qprev, a); TAKE(w->cst, a); TAKE(w->res, a); TAKE(w->d, a);
    TAKE(w->y, a); TAKE(w->delta, a); TAKE(w->op, a); TAKE(w->di_r, a); TAKE(w->flux, f);
    TAKE(w->lo_r, a); TAKE(w->up_r, a); TAKE(w->dth, a); TAKE(w->di_t, a);
    TAKE(w->lo_t, a); TAKE(w->up_t, a); TAKE(w->rat_r, a); TAKE(w->u_t, a);
    TAKE(w->rat_t, a); TAKE(w->x_t, a); TAKE(w->rhs_t, a); (void)nth;
    TAKE(w->f_cp_r, MAX_SHIFTS * a); TAKE(w->f_inv_r, MAX_SHIFTS * a);
    TAKE(w->f_cp_t, MAX_SHIFTS * a); TAKE(w->f_inv_t, MAX_SHIFTS * a);
    TAKE(w->f_v_t, MAX_SHIFTS * a); TAKE(w->f_den_t, MAX_SHIFTS * ni);
#undef TAKE
    return 0;
}

/* Geometry factors and the spatial phasors B = a_f e^{-i phi} + a_b e^{+i phi}. */
static void geometry(const problem *pb, work *w)
{
    const double *rho = pb->rho;
    for (int i = 0; i < pb->ni; i++) {
        w->g[i] = 1.0 / (pb->sigma * rho[i + 1] * (0.5 * (rho[i + 2] - rho[i])));
        w->wt[i] = 1.0 / (2.0 * pb->sigma * (rho[i + 1] * rho[i + 1]) * (pb->dtheta * pb->dtheta));
    }
    for (int f = 0; f < pb->M; f++)
        w->wr[f] = 0.25 * (rho[f + 1] + rho[f]) / (rho[f + 1] - rho[f]);
    for (int j = 0; j < pb->nth; j++) {
        double phn = j * pb->dphi, phf = phn + 0.5 * pb->dphi;
        double cn = cos(phn), sn = sin(phn), cf = cos(phf), sf = sin(phf);
        /* a e^{-i phi} + b e^{i phi} */
        w->bn_re[j] = (pb->af_re * cn + pb->af_im * sn) + (pb->ab_re * cn - pb->ab_im * sn);
        w->bn_im[j] = (pb->af_im * cn - pb->af_re * sn) + (pb->ab_im * cn + pb->ab_re * sn);
        w->bf_re[j] = (pb->af_re * cf + pb->af_im * sf) + (pb->ab_re * cf - pb->ab_im * sf);
        w->bf_im[j] = (pb->af_im * cf - pb->af_re * sf) + (pb->ab_im * cf + pb->ab_re * sf);
    }
}

/* Gap at time level n: H at nodes, radial face coefficients wr H^3, theta face wt H^3, W at
 * theta faces. */
static void levels(const problem *pb, work *w, int n, double *hn, double *cr, double *ct,
                   double *wf)
{
    const int nth = pb->nth;
    double tau = 2.0 * M_PI * n / pb->nsteps;
    double e_re = cos(tau), e_im = sin(tau);
    for (int j = 0; j < nth; j++) {
        w->wn[j] = e_re * w->bn_re[j] - e_im * w->bn_im[j];
        wf[j] = e_re * w->bf_re[j] - e_im * w->bf_im[j];
    }
    for (int i = 0; i < pb->ni; i++) {
        double rn = pb->r_node[i + 1];
        for (int j = 0; j < nth; j++) {
            double h = 1.0 - rn * w->wn[j];
            double ht = 1.0 - rn * wf[j];
            hn[i * nth + j] = h;
            ct[i * nth + j] = w->wt[i] * (ht * ht * ht);
        }
    }
    for (int f = 0; f < pb->M; f++) {
        double rf = pb->r_face[f];
        for (int j = 0; j < nth; j++) {
            double h = 1.0 - rf * w->wn[j];
            cr[f * nth + j] = w->wr[f] * (h * h * h);
        }
    }
}

/* out = A(H) q with Q = 1 on both radial edges. */
static void apply_operator(const problem *pb, work *w, const double *q, const double *cr,
                           const double *ct, double *out)
{
    const int nth = pb->nth, ni = pb->ni;
    double *flux = w->flux;
    for (int f = 0; f <= ni; f++) {
        for (int j = 0; j < nth; j++) {
            double qa = (f == 0) ? 1.0 : q[(f - 1) * nth + j];
            double qb = (f == ni) ? 1.0 : q[f * nth + j];
            flux[f * nth + j] = cr[f * nth + j] * (qb - qa);
        }
    }
    for (int i = 0; i < ni; i++) {
        const double *qi = q + (size_t)i * nth, *ci = ct + (size_t)i * nth;
        double *oi = out + (size_t)i * nth;
        /* theta flux at face j+1/2; the face before j = 0 is the last one (periodic) */
        double ft_prev = ci[nth - 1] * (qi[0] - qi[nth - 1]);
        for (int j = 0; j < nth; j++) {
            int jp = (j + 1 == nth) ? 0 : j + 1;
            double ft = ci[j] * (qi[jp] - qi[j]);
            oi[j] = w->g[i] * (flux[(i + 1) * nth + j] - flux[i * nth + j]) + (ft - ft_prev);
            ft_prev = ft;
        }
    }
}

/* Thomas algorithm down the radial index, all theta columns at once (solve_tridiag_columns in
 * squeeze_ref.py), split into the factorisation (cp and the reciprocal pivots, rhs-free) and the
 * solve: the same arithmetic as one pass, so that a factorisation serves every correction of a
 * step that uses its shift. */
static void factor_radial(const problem *pb, const double *lo, const double *di, const double *up,
                          double *cp, double *inv)
{
    const int nth = pb->nth, ni = pb->ni;
    for (int j = 0; j < nth; j++) {
        inv[j] = 1.0 / di[j];
        cp[j] = up[j] * inv[j];
    }
    for (int i = 1; i < ni; i++) {
        for (int j = 0; j < nth; j++) {
            size_t k = (size_t)i * nth + j;
            inv[k] = 1.0 / (di[k] - lo[k] * cp[k - nth]);
            cp[k] = up[k] * inv[k];
        }
    }
}

static void solve_radial(const problem *pb, const double *lo, const double *cp, const double *inv,
                         const double *rhs, double *x)
{
    const int nth = pb->nth, ni = pb->ni;
    for (int j = 0; j < nth; j++) x[j] = rhs[j] * inv[j];
    for (int i = 1; i < ni; i++) {
        for (int j = 0; j < nth; j++) {
            size_t k = (size_t)i * nth + j;
            x[k] = (rhs[k] - lo[k] * x[k - nth]) * inv[k];
        }
    }
    for (int i = ni - 2; i >= 0; i--) {
        for (int j = 0; j < nth; j++) {
            size_t k = (size_t)i * nth + j;
            x[k] = x[k] - cp[k] * x[k + nth];
        }
    }
}

/* Periodic tridiagonal solves of all ni rows of length n >= 3 at once (solve_periodic_rows in
 * squeeze_ref.py): the same arithmetic, row by row, as one solve per row, but with the loop over
 * ROW_BLOCK rows inside the loop over j, so that the rows' independent recurrences overlap in
 * the pipeline instead of each waiting on its own chain, while the block's six arrays stay in
 * the L1 cache (all 31 rows of a 32-point period do not: 48 KB). Arrays are (ni, n) row-major.
 * Split like the radial solve: the factorisation holds cp, the reciprocal pivots, the rhs-free
 * second solution v (after its back substitution) and each row's closing denominator. */
#define ROW_BLOCK 8

static void factor_periodic(int ni, int n, const double *lo, const double *di, const double *up,
                            double *cp, double *inv, double *v, double *den)
{
    const int m = n - 1;
    for (int i0 = 0; i0 < ni; i0 += ROW_BLOCK) {
        const int i1 = (i0 + ROW_BLOCK < ni) ? i0 + ROW_BLOCK : ni;
        for (int i = i0; i < i1; i++) {
            size_t k = (size_t)i * n;
            inv[k] = 1.0 / di[k];
            cp[k] = up[k] * inv[k];
            v[k] = -lo[k] * inv[k];
        }
        for (int j = 1; j < m; j++) {
            for (int i = i0; i < i1; i++) {
                size_t k = (size_t)i * n + j;
                inv[k] = 1.0 / (di[k] - lo[k] * cp[k - 1]);
                cp[k] = up[k] * inv[k];
                double vr = (j == m - 1) ? -up[(size_t)i * n + m - 1] : 0.0;
                v[k] = (vr - lo[k] * v[k - 1]) * inv[k];
            }
        }
        for (int j = m - 2; j >= 0; j--) {
            for (int i = i0; i < i1; i++) {
                size_t k = (size_t)i * n + j;
                v[k] = v[k] - cp[k] * v[k + 1];
            }
        }
        for (int i = i0; i < i1; i++) {
            size_t r = (size_t)i * n;
            den[i] = di[r + m] + up[r + m] * v[r] + lo[r + m] * v[r + m - 1];
        }
    }
}

static void solve_periodic(int ni, int n, const double *lo, const double *up, const double *cp,
                           const double *inv, const double *v, const double *den,
                           const double *rhs, double *u, double *x)
{
    const int m = n - 1;
    for (int i0 = 0; i0 < ni; i0 += ROW_BLOCK) {
        const int i1 = (i0 + ROW_BLOCK < ni) ? i0 + ROW_BLOCK : ni;
        for (int i = i0; i < i1; i++) {
            size_t k = (size_t)i * n;
            u[k] = rhs[k] * inv[k];
        }
        for (int j = 1; j < m; j++) {
            for (int i = i0; i < i1; i++) {
                size_t k = (size_t)i * n + j;
                u[k] = (rhs[k] - lo[k] * u[k - 1]) * inv[k];
            }
        }
        for (int j = m - 2; j >= 0; j--) {
            for (int i = i0; i < i1; i++) {
                size_t k = (size_t)i * n + j;
                u[k] = u[k] - cp[k] * u[k + 1];
            }
        }
        for (int i = i0; i < i1; i++) {
            size_t r = (size_t)i * n;
            double xl = (rhs[r + m] - up[r + m] * u[r] - lo[r + m] * u[r + m - 1]) / den[i];
            for (int j = 0; j < m; j++) x[r + j] = u[r + j] + xl * v[r + j];
            x[r + m] = xl;
        }
    }
}

/* Peaceman-Rachford shift cycle (see adi_shifts in squeeze_ref.py): geometric shifts over
 * [1/2, beta], beta = 1/2 + 2 min(max di_r/D, max di_t/D), about one per factor e, with di_t
 * the theta diagonal without D, half (ct_j + ct_{j-1}) (w->dth, made with the step's
 * off-diagonals). */
static int adi_shifts(const problem *pb, const work *w, double *shifts)
{
    const size_t a = (size_t)pb->ni * pb->nth;
    double mr = 0.0, mt = 0.0;
    /* the ratios first, in a loop of their own (the divisions vectorise), then the maxima */
    for (size_t k = 0; k < a; k++) {
        w->rat_r[k] = w->di_r[k] / w->d[k];
        w->rat_t[k] = w->dth[k] / w->d[k];
    }
    for (size_t k = 0; k < a; k++) {
        if (w->rat_r[k] > mr) mr = w->rat_r[k];
        if (w->rat_t[k] > mt) mt = w->rat_t[k];
    }
    double alpha = 0.5, beta = alpha + 2.0 * (mr < mt ? mr : mt);
    int count = (int)ceil(log(beta / alpha));
    if (count < 1) count = 1;
    if (count > MAX_SHIFTS) count = MAX_SHIFTS;
    for (int j = 0; j < count; j++) shifts[j] = alpha * pow(beta / alpha, (j + 0.5) / count);
    return count;
}

static void swap(double **a, double **b)
{
    double *t = *a;
    *a = *b;
    *b = t;
}

/* The kernel: n_periods periods from q (in/out); sums over the last period's levels. */
static void run(const problem *pb, work *w, double *q, double *sum_p, double *sum_h3q,
                double *sum_pdh, int n_periods, double inner_tol, int inner_max, double *traj,
                int use_traj, stats *st)
{
    const int nth = pb->nth, ni = pb->ni, fixed = inner_tol < 0.0;
    const size_t a = (size_t)ni * nth;
    const double dt = 2.0 * M_PI / pb->nsteps, half = 0.5 * dt;
    double rmax = 0.0;

    geometry(pb, w);
    for (int period = 0; period < n_periods; period++) {
        memset(sum_p, 0, a * sizeof(double));
        memset(sum_h3q, 0, a * sizeof(double));
        memset(sum_pdh, 0, a * sizeof(double));
        levels(pb, w, 0, w->hn, w->cr, w->ct, w->wf);
        for (int n = 0; n < pb->nsteps; n++) {
            /* after the first step, sqrt(Q^n) and A(H^n) Q^n are those of the previous step's
             * last residual evaluation (the same arithmetic on the same values: reused) */
            const int reuse = n > 0;
            for (int i = 0; i < ni; i++) {
                double mrn = -pb->r_node[i + 1];
                for (int j = 0; j < nth; j++) {
                    size_t k = (size_t)i * nth + j;
                    int jm = (j == 0) ? nth - 1 : j - 1;
                    double pk = reuse ? w->pn[k] : sqrt(q[k]), h = w->hn[k];
                    w->p[k] = pk;
                    sum_p[k] += pk;
                    sum_h3q[k] += h * h * h * q[k];
                    sum_pdh[k] += pk * (mrn * (w->wf[j] - w->wf[jm]));
                }
            }
            if (!reuse) apply_operator(pb, w, q, w->cr, w->ct, w->op);
            for (size_t k = 0; k < a; k++) w->cst[k] = w->hn[k] * w->p[k] + half * w->op[k];
            levels(pb, w, n + 1, w->h1, w->cr1, w->ct1, w->wf1);
            swap(&w->cr, &w->cr1);
            swap(&w->ct, &w->ct1);
            const double *cr = w->cr, *ct = w->ct;
            for (int i = 0; i < ni; i++) {
                double hg = -half * w->g[i], pg = half * w->g[i];
                for (int j = 0; j < nth; j++) {
                    size_t k = (size_t)i * nth + j;
                    w->lo_r[k] = hg * cr[i * nth + j];
                    w->up_r[k] = hg * cr[(i + 1) * nth + j];
                    w->di_r[k] = pg * (cr[i * nth + j] + cr[(i + 1) * nth + j]);
                }
            }
            /* theta off-diagonals of the step (fixed through its corrections) */
            for (int i = 0; i < ni && nth > 1; i++) {
                const double *ci = ct + (size_t)i * nth;
                double *lo = w->lo_t + (size_t)i * nth, *up = w->up_t + (size_t)i * nth;
                double *dth = w->dth + (size_t)i * nth;
                for (int j = 0; j < nth; j++) {
                    int jm = (j == 0) ? nth - 1 : j - 1;
                    lo[j] = -half * ci[jm];
                    up[j] = -half * ci[j];
                    dth[j] = half * (ci[j] + ci[jm]);
                }
            }
            /* initial guess: from the stored trajectory (traj[n+1] + Q^n - traj[n]), else linear
             * extrapolation from levels n-1, n (plain Q^n at n = 0); Q^n if not positive */
            if (traj != NULL && (use_traj || period > 0)) {
                const double *t0 = traj + (size_t)n * a, *t1 = t0 + a;
                int ok = 1;
                for (size_t k = 0; k < a; k++) {
                    double v = t1[k] + (q[k] - t0[k]);
                    w->qn[k] = v;
                    if (!(v > 0.0)) ok = 0;
                }
                if (!ok) memcpy(w->qn, q, a * sizeof(double));
            } else {
                int extrap = n > 0;
                for (size_t k = 0; k < a && extrap; k++)
                    if (!(2.0 * q[k] - w->qprev[k] > 0.0)) extrap = 0;
                for (size_t k = 0; k < a; k++)
                    w->qn[k] = extrap ? 2.0 * q[k] - w->qprev[k] : q[k];
            }
            if (traj != NULL) memcpy(traj + (size_t)n * a, q, a * sizeof(double));
            int it = 0, nshift = 1, refresh = 1;
            int factored[MAX_SHIFTS];
            double shifts[MAX_SHIFTS], drift = 0.0;
            for (;;) {
                apply_operator(pb, w, w->qn, cr, ct, w->op);
                rmax = 0.0;
                for (size_t k = 0; k < a; k++) {
                    double pq = sqrt(w->qn[k]);
                    double r = w->cst[k] + half * w->op[k] - w->h1[k] * pq;
                    w->pn[k] = pq;
                    w->res[k] = r;
                    double ar = fabs(r);
                    if (!(ar <= rmax)) rmax = ar; /* also propagates NaN */
                }
                /* the Newton diagonal is frozen after the first evaluation (chord corrections:
                 * the factorisations are reused, the residual is exact); a loop of its own, so
                 * that the divisions vectorise */
                if (refresh)
                    for (size_t k = 0; k < a; k++) w->d[k] = w->h1[k] / (2.0 * w->pn[k]);
                if (refresh) {
                    refresh = 0;
                    memset(factored, 0, sizeof factored);
                }
                if (fixed) {
                    if (it == inner_max) break;
                } else if (rmax <= inner_tol) {
                    break;
                } else if (it == inner_max || !isfinite(rmax)) {
                    st->status = STATUS_INNER_NOT_CONVERGED;
                    break;
                }
                if (it == 0) nshift = (nth > 1) ? adi_shifts(pb, w, shifts) : 1;
                if (nth == 1) shifts[0] = 0.5;
                int sh = it % nshift;
                double r = shifts[sh], rp = r + 0.5, r2 = 2.0 * r;
                double *cp_r = w->f_cp_r + (size_t)sh * a, *inv_r = w->f_inv_r + (size_t)sh * a;
                double *cp_t = w->f_cp_t + (size_t)sh * a, *inv_t = w->f_inv_t + (size_t)sh * a;
                double *v_t = w->f_v_t + (size_t)sh * a, *den_t = w->f_den_t + (size_t)sh * ni;
                if (!factored[sh]) { /* factorise on first use with this diagonal */
                    for (size_t k = 0; k < a; k++) w->di_t[k] = rp * w->d[k] + w->di_r[k];
                    factor_radial(pb, w->lo_r, w->di_t, w->up_r, cp_r, inv_r);
                    if (nth > 1) {
                        for (size_t k = 0; k < a; k++) w->x_t[k] = rp * w->d[k] + w->dth[k];
                        factor_periodic(ni, nth, w->lo_t, w->x_t, w->up_t, cp_t, inv_t, v_t,
                                        den_t);
                    }
                    factored[sh] = 1;
                }
                solve_radial(pb, w->lo_r, cp_r, inv_r, w->res, w->y);
                if (nth > 1) {
                    for (size_t k = 0; k < a; k++) w->rhs_t[k] = r2 * w->d[k] * w->y[k];
                    solve_periodic(ni, nth, w->lo_t, w->up_t, cp_t, inv_t, v_t, den_t, w->rhs_t,
                                   w->u_t, w->delta);
                } else {
                    for (size_t k = 0; k < a; k++) w->delta[k] = w->y[k];
                }
                int bad = 0;
                double dmax = 0.0, qmin = INFINITY;
                for (size_t k = 0; k < a; k++) {
                    double v = w->qn[k] + w->delta[k], ad = fabs(w->delta[k]);
                    w->qn[k] = v;
                    if (!(v > 0.0) || !isfinite(v)) bad = 1;
                    if (ad > dmax) dmax = ad;
                    if (v < qmin) qmin = v;
                }
                it++;
                if (bad) {
                    st->status = STATUS_NONPOSITIVE;
                    break;
                }
                drift += dmax / qmin;
                if (drift > CHORD_DRIFT) {
                    refresh = 1;
                    drift = 0.0;
                }
            }
            st->inner_total += it;
            if (it > st->inner_peak) st->inner_peak = it;
            if (!(rmax <= st->inner_res)) st->inner_res = rmax;
            if (st->status != STATUS_OK) {
                memcpy(q, w->qn, a * sizeof(double));
                return;
            }
            memcpy(w->qprev, q, a * sizeof(double));
            memcpy(q, w->qn, a * sizeof(double));
            swap(&w->hn, &w->h1);
            swap(&w->wf, &w->wf1);
        }
        if (traj != NULL) memcpy(traj + (size_t)pb->nsteps * a, q, a * sizeof(double));
    }
}

static int get_buf(PyObject *obj, Py_buffer *view, Py_ssize_t n, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) != 0) return -1;
    if (view->itemsize != (Py_ssize_t)sizeof(double) || view->format == NULL ||
        strcmp(view->format, "d") != 0 || view->len != n * (Py_ssize_t)sizeof(double)) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd contiguous float64 values", name, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(period_map_doc,
"period_map(rho, r_node, r_face, q, sum_p, sum_h3q, sum_pdh, nth, dtheta, dphi, sigma,\n"
"           af_re, af_im, ab_re, ab_im, nsteps, n_periods, inner_tol, inner_max,\n"
"           traj=None, use_traj=0)\n"
"--\n\n"
"Integrate n_periods periods of the nondimensional squeeze-film scheme from Q = q.\n\n"
"rho, r_node: (M+1,) radial nodes and mode shape; r_face: (M,) mode shape at faces;\n"
"q: ((M-1)*nth,) Q = P^2 at interior nodes, overwritten with the final state;\n"
"sum_p, sum_h3q, sum_pdh: ((M-1)*nth,) outputs, sums over the last period's time levels.\n"
"Returns (status, inner_total, inner_peak, inner_res); status 0 ok, 1 a step's Newton/ADI\n"
"iteration did not reach inner_tol in inner_max corrections, 2 Q became <= 0 or not finite.\n"
"inner_tol < 0: exactly inner_max corrections per step. The GIL is released while running.\n"
"traj: ((nsteps+1)*(M-1)*nth,) or None, overwritten with the last period's levels; use_traj:\n"
"predict each step from the trajectory traj holds on entry (from the 2nd period on always).\n"
"Inputs are validated by sim.squeeze; see sim/squeeze_ref.py for the scheme.");

static PyObject *py_period_map(PyObject *self, PyObject *args)
{
    (void)self;
    PyObject *o_rho, *o_rn, *o_rf, *o_q, *o_sp, *o_sh, *o_sd, *o_tr = Py_None;
    problem pb;
    int n_periods, inner_max, use_traj = 0;
    double inner_tol;
    if (!PyArg_ParseTuple(args, "OOOOOOOidddddddiidi|Oi", &o_rho, &o_rn, &o_rf, &o_q, &o_sp,
                          &o_sh, &o_sd, &pb.nth, &pb.dtheta, &pb.dphi, &pb.sigma, &pb.af_re,
                          &pb.af_im, &pb.ab_re, &pb.ab_im, &pb.nsteps, &n_periods, &inner_tol,
                          &inner_max, &o_tr, &use_traj))
        return NULL;
    Py_buffer b_rho;
    if (PyObject_GetBuffer(o_rho, &b_rho, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) != 0) return NULL;
    Py_ssize_t np1 = b_rho.len / (Py_ssize_t)sizeof(double);
    PyBuffer_Release(&b_rho);
    if (np1 < 4 || pb.nth < 1 || (pb.nth > 1 && pb.nth < 3) || pb.nsteps < 2 || n_periods < 1 ||
        inner_max < 0) {
        PyErr_SetString(PyExc_ValueError, "period_map: grid or count out of range");
        return NULL;
    }
    pb.M = (int)(np1 - 1);
    pb.ni = pb.M - 1;
    Py_ssize_t a = (Py_ssize_t)pb.ni * pb.nth;
    Py_buffer views[8];
    PyObject *objs[8] = {o_rho, o_rn, o_rf, o_q, o_sp, o_sh, o_sd, o_tr};
    Py_ssize_t sizes[8] = {np1, np1, pb.M, a, a, a, a, (Py_ssize_t)(pb.nsteps + 1) * a};
    const char *names[8] = {"rho", "r_node", "r_face", "q", "sum_p", "sum_h3q", "sum_pdh", "traj"};
    int nviews = (o_tr == Py_None) ? 7 : 8;
    int got = 0;
    for (; got < nviews; got++)
        if (get_buf(objs[got], &views[got], sizes[got], got >= 3, names[got]) != 0) break;
    if (got < nviews) {
        for (int i = 0; i < got; i++) PyBuffer_Release(&views[i]);
        return NULL;
    }
    pb.rho = (const double *)views[0].buf;
    pb.r_node = (const double *)views[1].buf;
    pb.r_face = (const double *)views[2].buf;
    stats st = {STATUS_OK, 0, 0, 0.0};
    work w;
    int alloc_failed;
    Py_BEGIN_ALLOW_THREADS
    alloc_failed = work_alloc(&w, &pb);
    if (!alloc_failed) {
        run(&pb, &w, (double *)views[3].buf, (double *)views[4].buf, (double *)views[5].buf,
            (double *)views[6].buf, n_periods, inner_tol, inner_max,
            nviews == 8 ? (double *)views[7].buf : NULL, use_traj, &st);
        free(w.block);
    }
    Py_END_ALLOW_THREADS
    for (int i = 0; i < nviews; i++) PyBuffer_Release(&views[i]);
    if (alloc_failed) return PyErr_NoMemory();
    return Py_BuildValue("(ilid)", st.status, st.inner_total, st.inner_peak, st.inner_res);
}

static PyMethodDef methods[] = {
    {"period_map", py_period_map, METH_VARARGS, period_map_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_squeeze",
    "C kernel of the squeeze-film solver (see sim/squeeze.py and sim/squeeze_ref.py).", -1,
    methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__squeeze(void)
{
    return PyModule_Create(&module);
}
