/*
 * sim._plant: the emulated bench's physics step in C (the plant kernel).
 *
 * sim/plant.py is the executable specification (Plant._step_py, Plant._update_film,
 * Plant._rotor, the accumulators of Plant.capture_iter and the sample loop of
 * sim.operations.encoder_capture); this file performs the same arithmetic in the same order,
 * so a trajectory stepped here is bit-for-bit the Python one (tests/test_plant_kernel.py):
 *
 *   - complex arithmetic as CPython's complexobject.c (c_prod, c_quot: Smith's division) and
 *     cmath.exp (exp, cos, sin of libm): the same libm, so the same results;
 *   - no contraction into fused multiply-adds (-ffp-contract=off in setup.py): Python rounds
 *     every product;
 *   - a float times a complex as CPython 3.11 does it (the float made complex: x*0 terms).
 *
 * The state lives in the C base type PlantState of sim.plant.Plant (t, th1, w1, th2, w2,
 * stuck1, stuck2, gap, torque, contact_torque are its members), so a kernel call reads and
 * writes no Python attributes besides the envelope list x. Plant binds three float64 buffers
 * (_kbind): the constants and the film table (cfg), the envelope coefficients (coef) and
 * the rotor discretisations (mats); layouts below, built by sim/plant.py.
 *
 * The position loop (_kloop) runs stretches of sim.operations.loop_run's ticks here too: the
 * loop law of drivers/looplaw.py, the reference, the path's modal forces, the log records and
 * the plant steps, with the same arithmetic in the same order (tests/test_loop_kernel.py),
 * the interpreter lock released while it ticks; the Python tick stays the specification and
 * the fallback.
 *
 * Buffer protocol only (no NumPy headers).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <float.h>
#include <math.h>
#include <string.h>

/* cfg: rotor and film constants, then the film table's three columns */
#define CFG_KT 0
#define CFG_CT 1
#define CFG_C1 2
#define CFG_C2 3
#define CFG_C0 4
#define CFG_STICTION 5
#define CFG_BETA 6
#define CFG_LOGP_MIN 7
#define CFG_DLOGP 8
#define CFG_NP 9
#define CFG_HEAD 10
/* coef: per envelope mode j (1, 2, uniform) G_j, lambda_j, exp(-lambda_j dt) as re, im; then
 * the dt those exponentials are for */
#define COEF_MODE 6
#define COEF_DT 18
#define COEF_LEN 19
/* mats: rows of (step in ns, Phi 4x4 row-major, Gamma 4x2 row-major) */
#define MAT_ROW 25

#define CM_LARGE_DOUBLE (DBL_MAX / 4.)
#define CM_LOG_LARGE_DOUBLE (log(CM_LARGE_DOUBLE))

typedef struct {
    double re, im;
} cplx;

static inline cplx c_sum(cplx a, cplx b) { cplx r = {a.re + b.re, a.im + b.im}; return r; }
static inline cplx c_diff(cplx a, cplx b) { cplx r = {a.re - b.re, a.im - b.im}; return r; }

static inline cplx c_prod(cplx a, cplx b)
{
    cplx r;
    r.re = a.re * b.re - a.im * b.im;
    r.im = a.re * b.im + a.im * b.re;
    return r;
}

/* complex / complex as CPython's _Py_c_quot (Smith's algorithm) */
static inline cplx c_quot(cplx a, cplx b)
{
    cplx r;
    const double abs_bre = b.re < 0 ? -b.re : b.re;
    const double abs_bim = b.im < 0 ? -b.im : b.im;
    if (abs_bre >= abs_bim) {
        if (abs_bre == 0.0) {
            r.re = r.im = NAN;    /* Python raises; the Python side never divides by 0 */
        }
        else {
            const double ratio = b.im / b.re;
            const double denom = b.re + b.im * ratio;
            r.re = (a.re + a.im * ratio) / denom;
            r.im = (a.im - a.re * ratio) / denom;
        }
    }
    else if (abs_bim >= abs_bre) {
        const double ratio = b.re / b.im;
        const double denom = b.re * ratio + b.im;
        r.re = (a.re * ratio + a.im) / denom;
        r.im = (a.im * ratio - a.re) / denom;
    }
    else {
        r.re = r.im = NAN;
    }
    return r;
}

/* cmath.exp for finite arguments (CPython's cmath_exp_impl) */
static inline cplx c_exp(cplx z)
{
    cplx r;
    if (!isfinite(z.re) || !isfinite(z.im)) {
        r.re = r.im = NAN;        /* the plant's exponents are always finite */
        return r;
    }
    if (z.re > CM_LOG_LARGE_DOUBLE) {
        const double l = exp(z.re - 1.);
        r.re = l * cos(z.im) * M_E;
        r.im = l * sin(z.im) * M_E;
    }
    else {
        const double l = exp(z.re);
        r.re = l * cos(z.im);
        r.im = l * sin(z.im);
    }
    return r;
}

/* a complex times a float, as CPython 3.11 does it (the float made complex) */
static inline cplx c_scale(cplx a, double f)
{
    cplx b = {f, 0.0};
    return c_prod(a, b);
}

typedef struct {
    PyObject_HEAD
    double t, th1, w1, th2, w2, gap, torque, contact_torque;
    char stuck1, stuck2;
    int bound;
    Py_buffer cfg_view, coef_view, mats_view;
    const double *cfg;
    double *coef;
    const double *mats;
    Py_ssize_t n_mats, n_p, last_mat;
} PlantState;

/* what one call steps with: constants, ring coefficients, film columns */
typedef struct {
    double k_t, c_t, c1, c2, c0, stiction, beta, logp_min, dlogp, n_p1;
    const double *g, *tp, *ct;
    Py_ssize_t n_p;
    cplx s[3];          /* G_j Q_j, the envelopes' steady states */
    int ring;
} consts;

/* the mutable state of one call, in locals (written back at the end) */
typedef struct {
    double t, th1, w1, th2, w2, gap, torque, contact;
    int stuck1, stuck2;
    cplx x[3];
} state;

static void load_consts(const PlantState *self, consts *c)
{
    const double *cfg = self->cfg;
    c->k_t = cfg[CFG_KT];
    c->c_t = cfg[CFG_CT];
    c->c1 = cfg[CFG_C1];
    c->c2 = cfg[CFG_C2];
    c->c0 = cfg[CFG_C0];
    c->stiction = cfg[CFG_STICTION];
    c->beta = cfg[CFG_BETA];
    c->logp_min = cfg[CFG_LOGP_MIN];
    c->dlogp = cfg[CFG_DLOGP];
    c->n_p = self->n_p;
    c->n_p1 = (double)(self->n_p - 1);
    c->g = cfg + CFG_HEAD;
    c->tp = c->g + self->n_p;
    c->ct = c->tp + self->n_p;
}

/* the rotor discretisation for dt (keyed by the step in whole ns, as Plant._rotor_matrices),
 * or NULL when Python has not supplied it yet */
static const double *find_mats(PlantState *self, double dt)
{
    const double key = nearbyint(dt * 1e9);     /* Python's round(): half to even */
    const double *m = self->mats + self->last_mat * MAT_ROW;
    if (self->n_mats > 0 && m[0] == key) return m + 1;
    for (Py_ssize_t i = 0; i < self->n_mats; i++) {
        m = self->mats + i * MAT_ROW;
        if (m[0] == key) {
            self->last_mat = i;
            return m + 1;
        }
    }
    return NULL;
}

/* exp(-lambda_j dt) for a new dt (Plant._coefficients: cmath.exp(-lam * dt)) */
static void update_exponentials(double *coef, double dt)
{
    if (coef[COEF_DT] == dt) return;
    for (int j = 0; j < 3; j++) {
        double *m = coef + COEF_MODE * j;
        cplx nl = {-m[2], -m[3]};
        cplx e = c_exp(c_scale(nl, dt));
        m[4] = e.re;
        m[5] = e.im;
    }
    coef[COEF_DT] = dt;
}

/* Plant._update_film: gap, film torque and contact friction from the envelopes */
static inline void update_film(const consts *c, state *s)
{
    const cplx x1 = s->x[0], x2 = s->x[1];
    const double p = 0.5 * (x1.re * x1.re + x1.im * x1.im + x2.re * x2.re + x2.im * x2.im);
    /* (x1 * x2.conjugate()).imag, as c_prod computes it */
    const double d = x1.re * (-x2.im) + x1.im * x2.re;
    if (p <= 1e-20) {
        s->gap = c->g[0];
        s->torque = 0.0;
        s->contact = c->ct[0];
        return;
    }
    const double xx = (log(p) - c->logp_min) / c->dlogp;
    if (xx >= c->n_p1) {
        const Py_ssize_t k = c->n_p - 1;
        s->gap = c->g[k];
        s->torque = c->tp[k] * d;
        s->contact = c->ct[k];
        return;
    }
    const Py_ssize_t i = (Py_ssize_t)xx;
    const double w = xx - (double)i;
    const double *g = c->g, *t = c->tp, *ct = c->ct;
    s->gap = g[i] + w * (g[i + 1] - g[i]);
    s->torque = (t[i] + w * (t[i + 1] - t[i])) * d;
    s->contact = ct[i] + w * (ct[i + 1] - ct[i]);
}

/* Plant._rotor: one step of the two-inertia rotor with frictions and sticking */
static inline void rotor(const consts *c, const double *pg, state *s)
{
    const double *phi = pg, *gam = pg + 16;
    const double m = s->torque, contact = s->contact;
    const double th1 = s->th1, w1 = s->w1, th2 = s->th2, w2 = s->w2;
    const double spring = c->k_t * (th1 - th2) + c->c_t * (w1 - w2);
    double u1 = m - c->c2 * w1 * fabs(w1);
    double u2;
    int hold1 = 0, hold2 = 0;
    if (contact > 0.0) {
        if (s->stuck1 || w1 == 0.0) {
            const double net = u1 - spring - c->c1 * w1;
            if (fabs(net) <= contact) {
                hold1 = 1;
                u1 = spring + c->c1 * w1;
            }
            else {
                s->stuck1 = 0;
                u1 -= copysign(contact, net);
            }
        }
        else {
            u1 -= copysign(contact, w1);
        }
    }
    else {
        s->stuck1 = 0;
    }
    if (s->stuck2 || w2 == 0.0) {
        if (fabs(spring) <= c->stiction) {
            hold2 = 1;
            u2 = -spring;
        }
        else {
            s->stuck2 = 0;
            u2 = -copysign(c->c0, spring);
        }
    }
    else {
        u2 = -copysign(c->c0, w2);
    }
    double n1 = phi[0] * th1 + phi[1] * w1 + phi[2] * th2 + phi[3] * w2 + gam[0] * u1 + gam[1] * u2;
    double v1 = phi[4] * th1 + phi[5] * w1 + phi[6] * th2 + phi[7] * w2 + gam[2] * u1 + gam[3] * u2;
    double n2 = phi[8] * th1 + phi[9] * w1 + phi[10] * th2 + phi[11] * w2 + gam[4] * u1
                + gam[5] * u2;
    double v2 = phi[12] * th1 + phi[13] * w1 + phi[14] * th2 + phi[15] * w2 + gam[6] * u1
                + gam[7] * u2;
    if (hold1) {
        n1 = th1;
        v1 = 0.0;
        s->stuck1 = 1;
    }
    else if (contact > 0.0 && w1 != 0.0 && v1 * w1 < 0.0 &&
             fabs(m - c->k_t * (n1 - n2) - c->c_t * (v1 - v2)) <= contact) {
        v1 = 0.0;
        s->stuck1 = 1;
    }
    if (hold2) {
        n2 = th2;
        v2 = 0.0;
        s->stuck2 = 1;
    }
    else if (w2 != 0.0 && v2 * w2 < 0.0 && fabs(c->k_t * (n1 - n2) + c->c_t * v1) <= c->stiction) {
        v2 = 0.0;
        s->stuck2 = 1;
    }
    else {
        s->stuck2 = 0;
    }
    s->th1 = n1;
    s->w1 = v1;
    s->th2 = n2;
    s->w2 = v2;
}

/* Plant._step_py: envelopes, film, rotor, time (coef holds the exponentials for dt) */
static inline void step(const consts *c, const double *coef, const double *pg, double dt,
                        state *s)
{
    if (c->ring) {
        for (int j = 0; j < 3; j++) {
            const double *m = coef + COEF_MODE * j;
            const cplx e = {m[4], m[5]};
            s->x[j] = c_sum(c->s[j], c_prod(c_diff(s->x[j], c->s[j]), e));
        }
        update_film(c, s);
    }
    rotor(c, pg, s);
    s->t += dt;
}

/* the capture's accumulators before a step (Plant.capture_iter):
 * a_j += s_j dt + (x_j - s_j)(1 - e_j)/lambda_j;  acc_in += inputs dt */
static inline void accumulate(const consts *c, const double *coef, double dt, const state *s,
                              double *acc, const double *inputs, Py_ssize_t n_in)
{
    const cplx one = {1.0, 0.0};
    for (int j = 0; j < 3; j++) {
        const double *m = coef + COEF_MODE * j;
        const cplx e = {m[4], m[5]}, lam = {m[2], m[3]};
        const cplx term = c_sum(c_scale(c->s[j], dt),
                                c_quot(c_prod(c_diff(s->x[j], c->s[j]), c_diff(one, e)), lam));
        acc[2 * j] += term.re;
        acc[2 * j + 1] += term.im;
    }
    for (Py_ssize_t r = 0; r < n_in; r++) {
        const cplx in = {inputs[2 * r], inputs[2 * r + 1]};
        const cplx v = c_scale(in, dt);
        acc[6 + 2 * r] += v.re;
        acc[6 + 2 * r + 1] += v.im;
    }
}

/* ------------------------------------------------------------------ Python glue */

static void release(PlantState *self)
{
    if (self->bound) {
        PyBuffer_Release(&self->cfg_view);
        PyBuffer_Release(&self->coef_view);
        PyBuffer_Release(&self->mats_view);
        self->bound = 0;
    }
    self->cfg = NULL;
    self->coef = NULL;
    self->mats = NULL;
    self->n_mats = self->n_p = self->last_mat = 0;
}

static void PlantState_dealloc(PlantState *self)
{
    release(self);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int get_f64(PyObject *obj, Py_buffer *view, int writable, const char *name)
{
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) != 0) return -1;
    if (view->itemsize != (Py_ssize_t)sizeof(double) || view->format == NULL ||
        strcmp(view->format, "d") != 0) {
        PyErr_Format(PyExc_ValueError, "%s: expected contiguous float64 values", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(kbind_doc,
"_kbind(cfg, coef, mats)\n--\n\n"
"Bind the float64 buffers the kernel steps with (kept until the next _kbind):\n"
"cfg (constants, then the film table's gap, torque per D and contact columns),\n"
"coef (19, writable: G, lambda, exp(-lambda dt) per mode, then that dt),\n"
"mats (rows of 25: step in ns, Phi, Gamma; rows Python fills in later are seen).");

static PyObject *PlantState_kbind(PlantState *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 3) {
        PyErr_SetString(PyExc_TypeError, "_kbind(cfg, coef, mats) takes 3 arguments");
        return NULL;
    }
    Py_buffer v_cfg, v_coef, v_mats;
    if (get_f64(args[0], &v_cfg, 0, "cfg") != 0) return NULL;
    if (get_f64(args[1], &v_coef, 1, "coef") != 0) {
        PyBuffer_Release(&v_cfg);
        return NULL;
    }
    if (get_f64(args[2], &v_mats, 1, "mats") != 0) {
        PyBuffer_Release(&v_cfg);
        PyBuffer_Release(&v_coef);
        return NULL;
    }
    Py_ssize_t n_cfg = v_cfg.len / (Py_ssize_t)sizeof(double);
    const double *cfg = (const double *)v_cfg.buf;
    Py_ssize_t n_p = n_cfg >= CFG_HEAD ? (Py_ssize_t)cfg[CFG_NP] : -1;
    if (n_cfg < CFG_HEAD || n_p < 0 || n_p == 1 || n_cfg != CFG_HEAD + 3 * n_p ||
        v_coef.len != COEF_LEN * (Py_ssize_t)sizeof(double) ||
        v_mats.len % (MAT_ROW * (Py_ssize_t)sizeof(double)) != 0) {
        PyErr_SetString(PyExc_ValueError, "_kbind: buffer sizes do not match the layout");
        PyBuffer_Release(&v_cfg);
        PyBuffer_Release(&v_coef);
        PyBuffer_Release(&v_mats);
        return NULL;
    }
    release(self);
    self->cfg_view = v_cfg;
    self->coef_view = v_coef;
    self->mats_view = v_mats;
    self->bound = 1;
    self->cfg = cfg;
    self->coef = (double *)v_coef.buf;
    self->mats = (const double *)v_mats.buf;
    self->n_mats = v_mats.len / (MAT_ROW * (Py_ssize_t)sizeof(double));
    self->n_p = n_p;
    self->last_mat = 0;
    Py_RETURN_NONE;
}

/* read the envelopes (a list of 3 complex) and the modal forces (3 complex) */
static int read_xq(PyObject *x, PyObject *q, cplx xs[3], cplx qs[3])
{
    if (!PyList_CheckExact(x) || PyList_GET_SIZE(x) != 3) {
        PyErr_SetString(PyExc_TypeError, "x must be a list of 3 complex");
        return -1;
    }
    PyObject *qf = PySequence_Fast(q, "q must be a sequence of 3 complex");
    if (qf == NULL) return -1;
    if (PySequence_Fast_GET_SIZE(qf) != 3) {
        Py_DECREF(qf);
        PyErr_SetString(PyExc_TypeError, "q must be a sequence of 3 complex");
        return -1;
    }
    for (int j = 0; j < 3; j++) {
        Py_complex v = PyComplex_AsCComplex(PyList_GET_ITEM(x, j));
        Py_complex w = PyComplex_AsCComplex(PySequence_Fast_GET_ITEM(qf, j));
        xs[j].re = v.real;
        xs[j].im = v.imag;
        qs[j].re = w.real;
        qs[j].im = w.imag;
    }
    Py_DECREF(qf);
    return PyErr_Occurred() ? -1 : 0;
}

static int write_x(PyObject *x, const cplx xs[3])
{
    for (int j = 0; j < 3; j++) {
        PyObject *v = PyComplex_FromDoubles(xs[j].re, xs[j].im);
        if (v == NULL) return -1;
        if (PyList_SetItem(x, j, v) != 0) return -1;    /* steals v, drops the old item */
    }
    return 0;
}

/* set up consts and state for a call; -1 with an exception set on error */
static int begin(PlantState *self, PyObject *x, PyObject *q, int ring, consts *c, state *s)
{
    if (!self->bound) {
        PyErr_SetString(PyExc_RuntimeError, "plant kernel: _kbind first");
        return -1;
    }
    if (ring && self->n_p < 2) {
        PyErr_SetString(PyExc_RuntimeError, "plant kernel: a drive without a film table");
        return -1;
    }
    cplx qs[3];
    if (read_xq(x, q, s->x, qs) != 0) return -1;
    load_consts(self, c);
    c->ring = ring;
    for (int j = 0; j < 3; j++) {
        const double *m = self->coef + COEF_MODE * j;
        const cplx g = {m[0], m[1]};
        c->s[j] = c_prod(g, qs[j]);
    }
    s->t = self->t;
    s->th1 = self->th1;
    s->w1 = self->w1;
    s->th2 = self->th2;
    s->w2 = self->w2;
    s->gap = self->gap;
    s->torque = self->torque;
    s->contact = self->contact_torque;
    s->stuck1 = self->stuck1;
    s->stuck2 = self->stuck2;
    return 0;
}

static int end(PlantState *self, PyObject *x, const state *s, int ring)
{
    self->t = s->t;
    self->th1 = s->th1;
    self->w1 = s->w1;
    self->th2 = s->th2;
    self->w2 = s->w2;
    self->gap = s->gap;
    self->torque = s->torque;
    self->contact_torque = s->contact;
    self->stuck1 = (char)s->stuck1;
    self->stuck2 = (char)s->stuck2;
    return ring ? write_x(x, s->x) : 0;
}

static int opt_f64(PyObject *obj, Py_buffer *view, int writable, const char *name)
{
    if (obj == Py_None) {
        view->obj = NULL;
        view->buf = NULL;
        view->len = 0;
        return 0;
    }
    return get_f64(obj, view, writable, name);
}

static void opt_release(Py_buffer *view)
{
    if (view->obj != NULL) PyBuffer_Release(view);
}

PyDoc_STRVAR(krun_doc,
"_krun(x, q, dt, n, ring, acc=None, inputs=None, enc=None) -> int\n--\n\n"
"n steps of dt s with the modal forces q held (Plant._step_py n times); ring: the drive\n"
"frequency is > 0 (envelopes and film are stepped). acc (writable float64, 6 + 2 n_in):\n"
"the capture accumulators a1, a2, a0 and the inputs' sum, advanced before each step with\n"
"inputs (float64 view of n_in complex); enc (writable float64, >= n): the encoder angle\n"
"after each step. Returns n, or -1 (nothing stepped) when mats has no row for dt.");

static PyObject *PlantState_krun(PlantState *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs < 5 || nargs > 8) {
        PyErr_SetString(PyExc_TypeError,
                        "_krun(x, q, dt, n, ring, acc=None, inputs=None, enc=None)");
        return NULL;
    }
    const double dt = PyFloat_AsDouble(args[2]);
    const Py_ssize_t n = PyLong_AsSsize_t(args[3]);
    const int ring = PyObject_IsTrue(args[4]);
    if (PyErr_Occurred() || ring < 0) return NULL;
    if (n < 0) {
        PyErr_SetString(PyExc_ValueError, "_krun: n < 0");
        return NULL;
    }
    consts c;
    state s;
    if (begin(self, args[0], args[1], ring, &c, &s) != 0) return NULL;
    const double *pg = find_mats(self, dt);
    if (pg == NULL) return PyLong_FromLong(-1);
    Py_buffer v_acc, v_in, v_enc;
    if (opt_f64(nargs > 5 ? args[5] : Py_None, &v_acc, 1, "acc") != 0) return NULL;
    if (opt_f64(nargs > 6 ? args[6] : Py_None, &v_in, 0, "inputs") != 0) {
        opt_release(&v_acc);
        return NULL;
    }
    if (opt_f64(nargs > 7 ? args[7] : Py_None, &v_enc, 1, "enc") != 0) {
        opt_release(&v_acc);
        opt_release(&v_in);
        return NULL;
    }
    const Py_ssize_t n_in = (Py_ssize_t)(v_in.len / (2 * (Py_ssize_t)sizeof(double)));
    int bad = 0;
    if (v_acc.obj != NULL &&
        (!ring || v_in.obj == NULL ||
         v_acc.len != (6 + 2 * n_in) * (Py_ssize_t)sizeof(double)))
        bad = 1;
    if (v_enc.obj != NULL && v_enc.len < n * (Py_ssize_t)sizeof(double)) bad = 1;
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "_krun: acc/inputs/enc sizes do not match");
        opt_release(&v_acc);
        opt_release(&v_in);
        opt_release(&v_enc);
        return NULL;
    }
    double *coef = self->coef;
    if (ring) update_exponentials(coef, dt);
    double *acc = (double *)v_acc.buf, *enc = (double *)v_enc.buf;
    const double *inputs = (const double *)v_in.buf;
    const double b1 = 1.0 - c.beta, b = c.beta;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (acc != NULL) accumulate(&c, coef, dt, &s, acc, inputs, n_in);
        step(&c, coef, pg, dt, &s);
        if (enc != NULL) enc[i] = b1 * s.th1 + b * s.th2;
    }
    opt_release(&v_acc);
    opt_release(&v_in);
    opt_release(&v_enc);
    if (end(self, args[0], &s, ring) != 0) return NULL;
    return PyLong_FromSsize_t(n);
}

PyDoc_STRVAR(kgrid_doc,
"_kgrid(x, q, ring, t0, rate, j, m, per, pending, max_dt, out_t, out_th, out_thb)\n"
"    -> (done, pending, need_dt)\n--\n\n"
"The sample loop of sim.operations.encoder_capture from sample j (of t0 + j/rate).\n"
"per <= 1: record (t, encoder angle) in out_t/out_th, then step to the next sample time in\n"
"steps of min(max_dt, left) (until < 1e-12 s is left); m samples. pending: the interval\n"
"after sample j - 1 is not finished yet (first finish it, record nothing for it).\n"
"per > 1: m blocks of per samples: record (t, angle) at the block start, one step to\n"
"t0 + (j + per)/rate, the angle there in out_thb.\n"
"Returns the samples (blocks) recorded, whether the last one's interval is unfinished and\n"
"the step whose rotor discretisation mats lacks (0.0: none), at which it stopped.");

static PyObject *PlantState_kgrid(PlantState *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 13) {
        PyErr_SetString(PyExc_TypeError, "_kgrid takes 13 arguments");
        return NULL;
    }
    const int ring = PyObject_IsTrue(args[2]);
    const double t0 = PyFloat_AsDouble(args[3]);
    const double rate = PyFloat_AsDouble(args[4]);
    const long long j0 = PyLong_AsLongLong(args[5]);
    const Py_ssize_t m = PyLong_AsSsize_t(args[6]);
    const long long per = PyLong_AsLongLong(args[7]);
    int pending = PyObject_IsTrue(args[8]);
    const double max_dt = PyFloat_AsDouble(args[9]);
    if (PyErr_Occurred() || ring < 0 || pending < 0) return NULL;
    if (m < 0 || j0 < 0 || (per > 1 && pending)) {
        PyErr_SetString(PyExc_ValueError, "_kgrid: bad counts");
        return NULL;
    }
    consts c;
    state s;
    if (begin(self, args[0], args[1], ring, &c, &s) != 0) return NULL;
    Py_buffer v_t, v_th, v_thb;
    if (get_f64(args[10], &v_t, 1, "out_t") != 0) return NULL;
    if (get_f64(args[11], &v_th, 1, "out_th") != 0) {
        PyBuffer_Release(&v_t);
        return NULL;
    }
    if (opt_f64(args[12], &v_thb, 1, "out_thb") != 0) {
        PyBuffer_Release(&v_t);
        PyBuffer_Release(&v_th);
        return NULL;
    }
    const Py_ssize_t need = m * (Py_ssize_t)sizeof(double);
    if (v_t.len < need || v_th.len < need || (per > 1 && v_thb.len < need)) {
        PyErr_SetString(PyExc_ValueError, "_kgrid: output buffers too short");
        PyBuffer_Release(&v_t);
        PyBuffer_Release(&v_th);
        opt_release(&v_thb);
        return NULL;
    }
    double *out_t = (double *)v_t.buf, *out_th = (double *)v_th.buf;
    double *out_thb = (double *)v_thb.buf;
    double *coef = self->coef;
    const double b1 = 1.0 - c.beta, b = c.beta;
    Py_ssize_t done = 0;
    double missing = 0.0;
    if (per <= 1) {
        /* sample k (index j0 + done) at the start of its interval, then steps to sample k + 1;
         * pending: the interval up to sample j0 comes first */
        long long k = j0;
        for (;;) {
            if (!pending) {
                if (done >= m) break;
                out_t[done] = s.t;
                out_th[done] = b1 * s.th1 + b * s.th2;
                done++;
                k++;
                pending = 1;
            }
            const double t_next = t0 + (double)k / rate;
            while (t_next - s.t > 1e-12) {
                const double left = t_next - s.t;
                const double dt = left < max_dt ? left : max_dt;    /* min(max_dt, left) */
                const double *pg = find_mats(self, dt);
                if (pg == NULL) {
                    missing = dt;
                    goto out;
                }
                if (ring) update_exponentials(coef, dt);
                step(&c, coef, pg, dt, &s);
            }
            pending = 0;
        }
    }
    else {
        for (; done < m; done++) {
            const long long k = j0 + (long long)done * per;
            const double t_b = t0 + (double)(k + per) / rate;
            const double dt = t_b - s.t;
            const double *pg = find_mats(self, dt);
            if (pg == NULL) {
                missing = dt;
                break;
            }
            out_t[done] = s.t;
            out_th[done] = b1 * s.th1 + b * s.th2;
            if (ring) update_exponentials(coef, dt);
            step(&c, coef, pg, dt, &s);
            out_thb[done] = b1 * s.th1 + b * s.th2;
        }
    }
out:
    PyBuffer_Release(&v_t);
    PyBuffer_Release(&v_th);
    opt_release(&v_thb);
    if (end(self, args[0], &s, ring) != 0) return NULL;
    return Py_BuildValue("(nOd)", done, pending ? Py_True : Py_False, missing);
}

PyDoc_STRVAR(cexp_doc,
"_cexp(re, im) -> (re, im)\n--\n\n"
"cmath.exp as the kernel computes it (for the tests: it must be cmath.exp bit for bit).");

static PyObject *py_cexp(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "_cexp(re, im)");
        return NULL;
    }
    cplx z = {PyFloat_AsDouble(args[0]), PyFloat_AsDouble(args[1])};
    if (PyErr_Occurred()) return NULL;
    cplx r = c_exp(z);
    return Py_BuildValue("(dd)", r.re, r.im);
}

/* ------------------------------------------------------------------ the position loop
 *
 * drivers/looplaw.py (LoopLaw.tick, _integrate, _pid, _tick_settle) and the tick of
 * sim.operations.loop_run (encoder, reference, loop law, path interpolation, log record,
 * settle end, plant step) are the specification; the same arithmetic in the same order, so a
 * loop run here is bit for bit the Python one (tests/test_loop_kernel.py).
 *
 * law: the LoopLaw's slots as float64 (bools 0/1, ints as exact doubles), in this order
 * (sim.operations.LAW_FIELDS). */
enum {
    L_T, L_KP, L_KI, L_KD, L_KAW, L_AW, L_A, L_U_LO, L_U_HI, L_DZD, L_DZB, L_KFF, L_BIAS,
    L_INTEG, L_DERIV, L_THETA_PREV, L_LAST_U, L_LAST_UDZ, L_REST_IN, L_REST_OUT, L_RESTING,
    L_STILL, L_STILL_N, L_NRATE, L_FINE, L_NUDGING, L_N_THETA, L_N_DIR, L_N_U, L_N_FAIL,
    L_N_NEED, L_REF_PREV, L_ACOAST, L_UBRAKE, L_V, L_K, L_KA, L_TH_A, L_Q, L_BHYS, L_BRAKING,
    L_LEN
};

/* the loop-run constants (sim.operations._LoopKernel builds them) */
enum {
    R_T, R_TO_RAD, R_CPR2PI, R_BETA, R_U0, R_UM, R_WM, R_MODE, R_DTS, R_NSUB, R_EVERY, R_T0,
    R_SETTLE, R_T_LAST, R_HOOK, R_HOOK_NEXT, R_U_FIRST, R_INV_DU, R_LAST_J, R_RING, R_NREF,
    R_LEN
};
/* R_MODE: run_loop, closed-loop modulation (added to u_raw), open-loop modulation (u) */
#define MODE_LOOP 0
#define MODE_CLOSED 1
#define MODE_OPEN 2

/* the loop state carried between calls: tick index, reference segment, ticks rested, records
 * written, and the last tick's reference (counts), u, counts and modal forces */
enum { IO_I, IO_SEG, IO_RESTED, IO_NLOG, IO_REF, IO_U, IO_COUNTS, IO_Q, IO_LEN = IO_Q + 6 };

/* why a call returned */
#define K_DONE 0        /* i reached i_end */
#define K_HOOK 1        /* the plant's hook is due (after tick i - 1's step) */
#define K_SETTLED 2     /* the loop rested settle ticks: the run ends (record and step done) */
#define K_PYTHON 3      /* tick i needs Python (a reference segment of zero length) */
#define K_NO_MATS (-1)  /* mats lacks the rotor discretisation for dts: nothing was done */

typedef struct {
    double T, kp, ki, kd, kaw, a, u_lo, u_hi, dzd, dzb, kff, bias;
    double integ, deriv, theta_prev, last_u, last_udz;
    double rest_in, rest_out, nrate, n_theta, n_dir, n_u, n_need, ref_prev;
    double acoast, ubrake, v, th_a, q, bhys;
    long long aw, still, still_n, n_fail, k, ka;
    int resting, fine, nudging, braking;
} loop_law;

static void law_load(loop_law *L, const double *b)
{
    L->T = b[L_T];
    L->kp = b[L_KP];
    L->ki = b[L_KI];
    L->kd = b[L_KD];
    L->kaw = b[L_KAW];
    L->aw = (long long)b[L_AW];
    L->a = b[L_A];
    L->u_lo = b[L_U_LO];
    L->u_hi = b[L_U_HI];
    L->dzd = b[L_DZD];
    L->dzb = b[L_DZB];
    L->kff = b[L_KFF];
    L->bias = b[L_BIAS];
    L->integ = b[L_INTEG];
    L->deriv = b[L_DERIV];
    L->theta_prev = b[L_THETA_PREV];
    L->last_u = b[L_LAST_U];
    L->last_udz = b[L_LAST_UDZ];
    L->rest_in = b[L_REST_IN];
    L->rest_out = b[L_REST_OUT];
    L->resting = b[L_RESTING] != 0.0;
    L->still = (long long)b[L_STILL];
    L->still_n = (long long)b[L_STILL_N];
    L->nrate = b[L_NRATE];
    L->fine = b[L_FINE] != 0.0;
    L->nudging = b[L_NUDGING] != 0.0;
    L->n_theta = b[L_N_THETA];
    L->n_dir = b[L_N_DIR];
    L->n_u = b[L_N_U];
    L->n_fail = (long long)b[L_N_FAIL];
    L->n_need = b[L_N_NEED];
    L->ref_prev = b[L_REF_PREV];
    L->acoast = b[L_ACOAST];
    L->ubrake = b[L_UBRAKE];
    L->v = b[L_V];
    L->k = (long long)b[L_K];
    L->ka = (long long)b[L_KA];
    L->th_a = b[L_TH_A];
    L->q = b[L_Q];
    L->bhys = b[L_BHYS];
    L->braking = b[L_BRAKING] != 0.0;
}

/* the state a tick changes (the rest are settings) */
static void law_store(const loop_law *L, double *b)
{
    b[L_INTEG] = L->integ;
    b[L_DERIV] = L->deriv;
    b[L_THETA_PREV] = L->theta_prev;
    b[L_LAST_U] = L->last_u;
    b[L_LAST_UDZ] = L->last_udz;
    b[L_RESTING] = L->resting;
    b[L_STILL] = (double)L->still;
    b[L_FINE] = L->fine;
    b[L_NUDGING] = L->nudging;
    b[L_N_THETA] = L->n_theta;
    b[L_N_DIR] = L->n_dir;
    b[L_N_U] = L->n_u;
    b[L_N_FAIL] = (double)L->n_fail;
    b[L_N_NEED] = L->n_need;
    b[L_REF_PREV] = L->ref_prev;
    b[L_V] = L->v;
    b[L_K] = (double)L->k;
    b[L_KA] = (double)L->ka;
    b[L_TH_A] = L->th_a;
    b[L_BRAKING] = L->braking;
}

static inline double clip(double x, double lo, double hi)
{
    return x < lo ? lo : (x > hi ? hi : x);
}

/* LoopLaw._integrate */
static inline void law_integrate(loop_law *L, double e)
{
    const double T = L->T;
    if (L->aw == 1) {
        const double lu = L->last_u, ld = L->last_udz;
        if (!((lu >= L->u_hi && ld > L->u_hi && e > 0) ||
              (lu <= L->u_lo && ld < L->u_lo && e < 0)))
            L->integ = L->integ + L->ki * e * T;
    }
    else {
        L->integ = L->integ + L->ki * e * T;
        if (L->aw == 2) L->integ = L->integ + L->kaw * (L->last_u - L->last_udz) * T;
    }
}

/* LoopLaw._pid: PID + Coulomb feed-forward deadzone sign(e) */
static inline double law_pid(loop_law *L, double e, double dref, double extra)
{
    law_integrate(L, e);
    const double u_raw = L->kp * e + L->integ + L->deriv + L->kff * dref + L->bias + extra;
    const double u_dz = u_raw + (e > 0.0 ? L->dzd : (e < 0.0 ? -L->dzd : 0.0));
    const double u = clip(u_dz, L->u_lo, L->u_hi);
    L->last_u = u;
    L->last_udz = u_dz;
    return u;
}

/* LoopLaw._tick_settle: the settling law */
static double law_settle(loop_law *L, double e, double theta, double dref, double extra)
{
    const double T = L->T, q = L->q, a = L->a;
    double u;
    L->resting = 0;
    const int moved = theta != L->theta_prev;
    L->deriv = a * L->deriv - (1.0 - a) * L->kd * (theta - L->theta_prev) / T;
    L->theta_prev = theta;
    L->still = moved ? 0 : L->still + 1;
    L->k += 1;
    if (moved) {
        const long long n = L->k - L->ka;
        if (n >= 10 || (theta - L->th_a) * L->v <= 0.0) {
            L->v = (theta - L->th_a) / ((double)n * T);
            L->ka = L->k;
            L->th_a = theta;
        }
    }
    else {
        const double lim = q / ((double)L->still * T);
        if (L->v > lim) L->v = lim;
        else if (L->v < -lim) L->v = -lim;
    }
    const double ref = e + theta;
    if ((ref != L->ref_prev && fabs(ref - L->ref_prev) > 1e-9) || dref != 0.0) {
        L->fine = L->nudging = 0;
        L->still = 0;
    }
    L->ref_prev = ref;
    if (!L->fine) {
        if (L->still < L->still_n) {
            u = law_pid(L, e, dref, extra);
            const double v = L->v;
            const double curve = L->acoast * (e > 0.0 ? e : -e) * (L->braking ? L->bhys : 1.0);
            const int on = L->acoast > 0.0 && e * v > 0.0 && v * v >= curve;
            L->braking = on;
            if (on) {
                if (e > 0.0) {
                    if (u > L->bias - L->ubrake) u = L->bias - L->ubrake;
                }
                else if (u < L->bias + L->ubrake) {
                    u = L->bias + L->ubrake;
                }
                L->last_u = L->last_udz = u;
            }
            return u;
        }
        L->fine = 1;
        L->integ = 0.0;
    }
    const double ec = e - 0.5 * q;
    const double ae = ec < 0.0 ? -ec : ec;
    if (L->nudging) {
        if ((theta - L->n_theta) * L->n_dir < L->n_need) {
            L->n_u = L->n_u + L->nrate;
            u = clip(L->n_dir * L->n_u + L->bias, L->u_lo, L->u_hi);
            L->last_u = L->last_udz = u;
            return u;
        }
        L->nudging = 0;
        if (ae > L->rest_out) {
            L->fine = 0;
            L->integ = 0.0;
            return law_pid(L, e, dref, extra);
        }
    }
    else if (ae > L->rest_in && L->still >= L->still_n) {
        const double d = ec > 0.0 ? 1.0 : -1.0;
        if (theta == L->n_theta && d == L->n_dir) {
            L->n_fail += 1;
        }
        else {
            L->n_fail = 0;
            L->n_u = L->dzd;
        }
        L->nudging = 1;
        L->n_theta = theta;
        L->n_dir = d;
        L->n_need = ((double)L->n_fail + 0.5) * q;
        u = d * L->n_u + L->bias;
        L->last_u = L->last_udz = u;
        return u;
    }
    u = L->bias;
    L->last_u = L->last_udz = u;
    L->resting = ae <= L->rest_in;
    return u;
}

/* LoopLaw.tick; the caller has checked dzb != 0 (Python divides by it and would raise) */
static inline double law_tick(loop_law *L, double e, double theta, double dref, double extra)
{
    if (L->rest_in > 0.0) return law_settle(L, e, theta, dref, extra);
    const double T = L->T, a = L->a;
    law_integrate(L, e);
    L->deriv = a * L->deriv - (1.0 - a) * L->kd * (theta - L->theta_prev) / T;
    L->theta_prev = theta;
    const double u_raw = L->kp * e + L->integ + L->deriv + L->kff * dref + L->bias + extra;
    const double c = u_raw / L->dzb;
    const double u_dz = u_raw + L->dzd * (c < -1.0 ? -1.0 : (c > 1.0 ? 1.0 : c));
    const double u = clip(u_dz, L->u_lo, L->u_hi);
    L->last_u = u;
    L->last_udz = u_dz;
    return u;
}

static int get_i64(PyObject *obj, Py_buffer *view, const char *name)
{
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) != 0)
        return -1;
    if (view->itemsize != 8 || view->format == NULL ||
        (strcmp(view->format, "q") != 0 && strcmp(view->format, "l") != 0)) {
        PyErr_Format(PyExc_ValueError, "%s: expected contiguous int64 values", name);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

PyDoc_STRVAR(ltick_doc,
"_ltick(law, e, theta, dref, extra) -> u\n--\n\n"
"One LoopLaw.tick in C on the law's slots (float64, sim.operations.LAW_FIELDS order,\n"
"updated in place): for the tests, which compare it with drivers.looplaw tick by tick.");

static PyObject *py_ltick(PyObject *unused, PyObject *const *args, Py_ssize_t nargs)
{
    (void)unused;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "_ltick(law, e, theta, dref, extra)");
        return NULL;
    }
    const double e = PyFloat_AsDouble(args[1]), theta = PyFloat_AsDouble(args[2]);
    const double dref = PyFloat_AsDouble(args[3]), extra = PyFloat_AsDouble(args[4]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer v;
    if (get_f64(args[0], &v, 1, "law") != 0) return NULL;
    if (v.len != L_LEN * (Py_ssize_t)sizeof(double)) {
        PyBuffer_Release(&v);
        PyErr_SetString(PyExc_ValueError, "_ltick: law has the wrong length");
        return NULL;
    }
    loop_law L;
    law_load(&L, (const double *)v.buf);
    if (L.rest_in <= 0.0 && L.dzb == 0.0) {
        PyBuffer_Release(&v);
        PyErr_SetString(PyExc_ZeroDivisionError, "_ltick: dz_band = 0");
        return NULL;
    }
    const double u = law_tick(&L, e, theta, dref, extra);
    law_store(&L, (double *)v.buf);
    PyBuffer_Release(&v);
    return PyFloat_FromDouble(u);
}

/* one log record (and truth sample) of tick i at time t */
static inline void log_record(long long *li, double *lu, double *tr, Py_ssize_t n, double t0,
                              double t, double ref_c, double counts, double u, const state *s,
                              double b1, double b)
{
    li[3 * n] = (long long)nearbyint((t0 + t) * 1e9);  /* round(): half to even */
    li[3 * n + 1] = (long long)nearbyint(ref_c);
    li[3 * n + 2] = (long long)counts;
    lu[n] = u;
    if (tr != NULL) {
        tr[4 * n] = s->t;
        tr[4 * n + 1] = b1 * s->th1 + b * s->th2;
        tr[4 * n + 2] = s->th1;
        tr[4 * n + 3] = u;
    }
}

PyDoc_STRVAR(kloop_doc,
"_kloop(x, q, law, run, forces, ref, io, log_i, log_u, trace, i_end) -> int\n--\n\n"
"Ticks io[0] .. i_end - 1 of sim.operations.loop_run in C: encoder, reference, loop law\n"
"(law: LAW_FIELDS, updated), path interpolation of forces (float64 rows q1, q2, q0 as re,\n"
"im), log records (log_i int64 rows t_ns, ref_counts, counts; log_u; trace float64 rows\n"
"t, encoder angle, disk angle, u, or None) from record io[3] on, the settle end and nsub\n"
"plant steps of dts per tick, with the modal forces q of the start. run: the run's\n"
"constants, ref: the reference times then counts, io: the carried state (updated). The\n"
"interpreter lock is released while it ticks. Returns 0 (reached i_end), 1 (the plant's\n"
"hook is due), 2 (settled: the run ends), 3 (tick io[0] needs Python) or -1 (mats has no\n"
"row for dts: nothing done).");

static PyObject *PlantState_kloop(PlantState *self, PyObject *const *args, Py_ssize_t nargs)
{
    if (nargs != 11) {
        PyErr_SetString(PyExc_TypeError, "_kloop takes 11 arguments");
        return NULL;
    }
    const long long i_end = PyLong_AsLongLong(args[10]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer v[8];
    int got = 0, err = 0;
    /* law, run, forces, ref, io (float64), log_i (int64), log_u, trace (float64) */
    static const char *names[8] = {"law", "run", "forces", "ref", "io", "log_i", "log_u",
                                   "trace"};
    static const int writable[8] = {1, 0, 0, 0, 1, 1, 1, 1};
    for (; got < 8; got++) {
        PyObject *o = args[2 + got];
        int r;
        if (got == 5) r = get_i64(o, &v[got], names[got]);
        else if (got == 7) r = opt_f64(o, &v[got], 1, names[got]);
        else r = get_f64(o, &v[got], writable[got], names[got]);
        if (r != 0) {
            err = 1;
            break;
        }
    }
    PyObject *result = NULL;
    if (err) goto done;
    double *lawb = (double *)v[0].buf, *io = (double *)v[4].buf, *lu = (double *)v[6].buf;
    const double *run = (const double *)v[1].buf, *fq = (const double *)v[2].buf;
    const double *refb = (const double *)v[3].buf;
    long long *li = (long long *)v[5].buf;
    double *tr = (double *)v[7].buf;
    const Py_ssize_t n_forces = v[2].len / (6 * (Py_ssize_t)sizeof(double));
    const Py_ssize_t cap = v[6].len / (Py_ssize_t)sizeof(double);
    if (v[0].len != L_LEN * (Py_ssize_t)sizeof(double) ||
        v[1].len != R_LEN * (Py_ssize_t)sizeof(double) ||
        v[4].len != IO_LEN * (Py_ssize_t)sizeof(double) || v[5].len != 3 * v[6].len ||
        (tr != NULL && v[7].len != 4 * v[6].len)) {
        PyErr_SetString(PyExc_ValueError, "_kloop: buffer sizes do not match the layout");
        goto done;
    }
    const Py_ssize_t nref = (Py_ssize_t)run[R_NREF];
    const long long last_j = (long long)run[R_LAST_J];
    const long long every = (long long)run[R_EVERY], nsub = (long long)run[R_NSUB];
    const int mode = (int)run[R_MODE], ring = run[R_RING] != 0.0, hook = run[R_HOOK] != 0.0;
    long long i = (long long)io[IO_I];
    if (nref < 1 || v[3].len != 2 * nref * (Py_ssize_t)sizeof(double) || last_j < 0 ||
        last_j + 2 > n_forces || every < 1 || nsub < 1 || i < 0 ||
        (Py_ssize_t)io[IO_NLOG] + (i_end - i) / every + 2 > cap) {
        PyErr_SetString(PyExc_ValueError, "_kloop: bad run constants or log too short");
        goto done;
    }
    loop_law L;
    law_load(&L, lawb);
    if (L.rest_in <= 0.0 && L.dzb == 0.0 && mode != MODE_OPEN) {
        PyErr_SetString(PyExc_ZeroDivisionError, "_kloop: dz_band = 0");
        goto done;
    }
    const double dts = run[R_DTS];
    const double *pg = find_mats(self, dts);
    if (pg == NULL) {
        result = PyLong_FromLong(K_NO_MATS);
        goto done;
    }
    consts c;
    state s;
    if (begin(self, args[0], args[1], ring, &c, &s) != 0) goto done;
    double *coef = self->coef;
    if (ring) update_exponentials(coef, dts);
    const cplx g[3] = {{coef[0], coef[1]}, {coef[COEF_MODE], coef[COEF_MODE + 1]},
                       {coef[2 * COEF_MODE], coef[2 * COEF_MODE + 1]}};
    const double T = run[R_T], to_rad = run[R_TO_RAD], cpr2pi = run[R_CPR2PI];
    const double b = run[R_BETA], b1 = 1.0 - b, u0 = run[R_U0], um = run[R_UM];
    const double wm = run[R_WM], t0 = run[R_T0], t_last = run[R_T_LAST];
    const double u_first = run[R_U_FIRST], inv_du = run[R_INV_DU];
    const double hook_at = run[R_HOOK_NEXT] - 1e-12;    /* Plant._run_hook's test */
    const long long settle = (long long)run[R_SETTLE];
    const double *trf = refb, *crf = refb + nref;
    Py_ssize_t seg = (Py_ssize_t)io[IO_SEG], n_log = (Py_ssize_t)io[IO_NLOG];
    long long rested = (long long)io[IO_RESTED];
    double ref_c = io[IO_REF], u = io[IO_U], counts = io[IO_COUNTS];
    cplx q[3];
    for (int k = 0; k < 3; k++) {
        q[k].re = io[IO_Q + 2 * k];
        q[k].im = io[IO_Q + 2 * k + 1];
    }
    int status = K_DONE, bad_u = 0;
    Py_BEGIN_ALLOW_THREADS
    for (; i < i_end; i++) {
        const double t = (double)i * T;
        counts = floor((b1 * s.th1 + b * s.th2) * cpr2pi);
        if (mode == MODE_OPEN) {
            u = clip(u0 + um * sin(wm * t), -1.0, 1.0);
            ref_c = 0.0;
        }
        else {
            double slope;
            while (seg + 1 < nref && trf[seg + 1] <= t) seg++;
            if (seg + 1 < nref) {
                const double ta = trf[seg], tb = trf[seg + 1];
                if (tb - ta == 0.0) {       /* Python raises ZeroDivisionError here */
                    status = K_PYTHON;
                    break;
                }
                slope = (crf[seg + 1] - crf[seg]) / (tb - ta);
                ref_c = crf[seg] + slope * (t - ta);
            }
            else {
                slope = 0.0;
                ref_c = crf[seg];
            }
            const double theta = counts * to_rad;
            u = law_tick(&L, ref_c * to_rad - theta, theta, slope * to_rad,
                         mode == MODE_CLOSED ? u0 + um * sin(wm * t) : 0.0);
        }
        /* the path at u (LoopTicker.drive): j = int(x), which truncates toward 0 */
        const double xu = (u - u_first) * inv_du;
        if (!isfinite(xu)) {                /* a NaN u: Python's int() raises */
            bad_u = 1;
            break;
        }
        long long j;
        double w;
        if (xu <= -1.0) {                   /* int(x) < 0 */
            j = 0;
            w = 0.0;
        }
        else if (xu >= (double)(last_j + 1)) {  /* int(x) > last_j */
            j = last_j;
            w = 1.0;
        }
        else {
            j = (long long)xu;
            w = xu - (double)j;
        }
        for (int k = 0; k < 3; k++) {
            const cplx a0 = {fq[6 * j + 2 * k], fq[6 * j + 2 * k + 1]};
            const cplx a1 = {fq[6 * (j + 1) + 2 * k], fq[6 * (j + 1) + 2 * k + 1]};
            q[k] = c_sum(a0, c_scale(c_diff(a1, a0), w));
        }
        if (i % every == 0) log_record(li, lu, tr, n_log++, t0, t, ref_c, counts, u, &s, b1, b);
        int end_run = 0;
        if (settle && t >= t_last) {
            rested = L.resting ? rested + 1 : 0;
            if (rested >= settle) {
                if (i % every)
                    log_record(li, lu, tr, n_log++, t0, t, ref_c, counts, u, &s, b1, b);
                end_run = 1;
            }
        }
        for (int k = 0; k < 3; k++) c.s[k] = c_prod(g[k], q[k]);
        for (long long m = 0; m < nsub; m++) step(&c, coef, pg, dts, &s);
        if (end_run) {
            i++;
            status = K_SETTLED;
            break;
        }
        if (hook && s.t >= hook_at) {
            i++;
            status = K_HOOK;
            break;
        }
    }
    Py_END_ALLOW_THREADS
    law_store(&L, lawb);
    io[IO_I] = (double)i;
    io[IO_SEG] = (double)seg;
    io[IO_RESTED] = (double)rested;
    io[IO_NLOG] = (double)n_log;
    io[IO_REF] = ref_c;
    io[IO_U] = u;
    io[IO_COUNTS] = counts;
    for (int k = 0; k < 3; k++) {
        io[IO_Q + 2 * k] = q[k].re;
        io[IO_Q + 2 * k + 1] = q[k].im;
    }
    if (end(self, args[0], &s, ring) != 0) goto done;
    if (bad_u) {
        PyErr_SetString(PyExc_ValueError, "loop kernel: u is not a number");
        goto done;
    }
    result = PyLong_FromLong(status);
done:
    for (int k = 0; k < got; k++) {
        if (k == 7) opt_release(&v[k]);
        else PyBuffer_Release(&v[k]);
    }
    return result;
}

static PyMethodDef state_methods[] = {
    {"_kbind", (PyCFunction)(void (*)(void))PlantState_kbind, METH_FASTCALL, kbind_doc},
    {"_krun", (PyCFunction)(void (*)(void))PlantState_krun, METH_FASTCALL, krun_doc},
    {"_kgrid", (PyCFunction)(void (*)(void))PlantState_kgrid, METH_FASTCALL, kgrid_doc},
    {"_kloop", (PyCFunction)(void (*)(void))PlantState_kloop, METH_FASTCALL, kloop_doc},
    {"_ltick", (PyCFunction)(void (*)(void))py_ltick, METH_FASTCALL | METH_STATIC, ltick_doc},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef state_members[] = {
    {"t", T_DOUBLE, offsetof(PlantState, t), 0, "plant time, s"},
    {"th1", T_DOUBLE, offsetof(PlantState, th1), 0, "disk angle, rad"},
    {"w1", T_DOUBLE, offsetof(PlantState, w1), 0, "disk speed, rad/s"},
    {"th2", T_DOUBLE, offsetof(PlantState, th2), 0, "hub angle, rad"},
    {"w2", T_DOUBLE, offsetof(PlantState, w2), 0, "hub speed, rad/s"},
    {"gap", T_DOUBLE, offsetof(PlantState, gap), 0, "film gap, m"},
    {"torque", T_DOUBLE, offsetof(PlantState, torque), 0, "film torque, N m"},
    {"contact_torque", T_DOUBLE, offsetof(PlantState, contact_torque), 0,
     "contact friction torque, N m"},
    {"stuck1", T_BOOL, offsetof(PlantState, stuck1), 0, "disk held by contact friction"},
    {"stuck2", T_BOOL, offsetof(PlantState, stuck2), 0, "bearing stuck"},
    {NULL, 0, 0, 0, NULL},
};

static PyTypeObject PlantStateType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "sim._plant.PlantState",
    .tp_doc = PyDoc_STR("The plant's stepped state (base of sim.plant.Plant) and its kernel."),
    .tp_basicsize = sizeof(PlantState),
    .tp_itemsize = 0,
    .tp_flags = Py_TPFLAGS_DEFAULT | Py_TPFLAGS_BASETYPE,
    .tp_new = PyType_GenericNew,
    .tp_dealloc = (destructor)PlantState_dealloc,
    .tp_methods = state_methods,
    .tp_members = state_members,
};

/* ==================================================================== ramp_run (issue 16)
 * ramp_run steps a PlantState through steps whose modal
 * forces differ from step to step (a set_drive ramp's drive, evaluated by the device for
 * many steps at once). Each step is what _krun(x, q_k, dt_k, 1, ring) does, bit for bit:
 * the steady states G_j q_kj (as begin()), the exponentials for dt_k, then step().
 */

PyDoc_STRVAR(ramp_run_doc,
"ramp_run(state, x, qs, dts, ring, enc, tout) -> int\n--\n\n"
"Step the PlantState state len(dts) times: step k by dts[k] s with the modal forces\n"
"qs[k] (qs: float64, 6 per step: re, im of q1, q2, q0), as _krun(x, q_k, dts[k], 1,\n"
"ring) would; enc, tout (writable float64, >= len(dts)): the encoder angle and the\n"
"time after each step. Stops before a step whose rotor discretisation mats lacks;\n"
"returns the steps done.");

static PyObject *ramp_run(PyObject *mod, PyObject *const *args, Py_ssize_t nargs)
{
    (void)mod;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError, "ramp_run(state, x, qs, dts, ring, enc, tout)");
        return NULL;
    }
    if (!PyObject_TypeCheck(args[0], &PlantStateType)) {
        PyErr_SetString(PyExc_TypeError, "ramp_run: state must be a sim._plant.PlantState");
        return NULL;
    }
    PlantState *self = (PlantState *)args[0];
    const int ring = PyObject_IsTrue(args[4]);
    if (ring < 0) return NULL;
    Py_buffer v_q, v_dt;
    if (get_f64(args[2], &v_q, 0, "qs") != 0) return NULL;
    if (get_f64(args[3], &v_dt, 0, "dts") != 0) {
        PyBuffer_Release(&v_q);
        return NULL;
    }
    Py_buffer v_enc, v_t;
    if (get_f64(args[5], &v_enc, 1, "enc") != 0) {
        PyBuffer_Release(&v_q);
        PyBuffer_Release(&v_dt);
        return NULL;
    }
    if (get_f64(args[6], &v_t, 1, "tout") != 0) {
        PyBuffer_Release(&v_q);
        PyBuffer_Release(&v_dt);
        PyBuffer_Release(&v_enc);
        return NULL;
    }
    const Py_ssize_t n = v_dt.len / (Py_ssize_t)sizeof(double);
    if (v_q.len != 6 * n * (Py_ssize_t)sizeof(double) ||
        v_enc.len < n * (Py_ssize_t)sizeof(double) || v_t.len < n * (Py_ssize_t)sizeof(double)) {
        PyErr_SetString(PyExc_ValueError, "ramp_run: qs needs 6 values per step, enc and "
                                          "tout one");
        PyBuffer_Release(&v_q);
        PyBuffer_Release(&v_dt);
        PyBuffer_Release(&v_enc);
        PyBuffer_Release(&v_t);
        return NULL;
    }
    double *enc = (double *)v_enc.buf, *tout = (double *)v_t.buf;
    const double *qs = (const double *)v_q.buf, *dts = (const double *)v_dt.buf;
    /* begin() with the first step's forces (or none): constants, state, envelopes */
    PyObject *q0 = Py_BuildValue("(DDD)", &(Py_complex){n ? qs[0] : 0.0, n ? qs[1] : 0.0},
                                 &(Py_complex){n ? qs[2] : 0.0, n ? qs[3] : 0.0},
                                 &(Py_complex){n ? qs[4] : 0.0, n ? qs[5] : 0.0});
    if (q0 == NULL) {
        PyBuffer_Release(&v_q);
        PyBuffer_Release(&v_dt);
        PyBuffer_Release(&v_enc);
        PyBuffer_Release(&v_t);
        return NULL;
    }
    consts c;
    state s;
    const int bad = begin(self, args[1], q0, ring, &c, &s);
    Py_DECREF(q0);
    if (bad != 0) {
        PyBuffer_Release(&v_q);
        PyBuffer_Release(&v_dt);
        PyBuffer_Release(&v_enc);
        PyBuffer_Release(&v_t);
        return NULL;
    }
    const double b1 = 1.0 - c.beta, b = c.beta;
    double *coef = self->coef;
    Py_ssize_t k = 0;
    for (; k < n; k++) {
        const double dt = dts[k];
        const double *pg = find_mats(self, dt);
        if (pg == NULL) break;
        for (int j = 0; j < 3; j++) {
            const double *m = coef + COEF_MODE * j;
            const cplx g = {m[0], m[1]};
            const cplx q = {qs[6 * k + 2 * j], qs[6 * k + 2 * j + 1]};
            c.s[j] = c_prod(g, q);
        }
        if (ring) update_exponentials(coef, dt);
        step(&c, coef, pg, dt, &s);
        enc[k] = b1 * s.th1 + b * s.th2;
        tout[k] = s.t;
    }
    PyBuffer_Release(&v_q);
    PyBuffer_Release(&v_dt);
    PyBuffer_Release(&v_enc);
    PyBuffer_Release(&v_t);
    if (end(self, args[1], &s, ring) != 0) return NULL;
    return PyLong_FromSsize_t(k);
}

static PyMethodDef module_methods[] = {
    {"_cexp", (PyCFunction)(void (*)(void))py_cexp, METH_FASTCALL, cexp_doc},
    {"ramp_run", (PyCFunction)(void (*)(void))ramp_run, METH_FASTCALL, ramp_run_doc},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_plant",
    "C kernel of the emulated bench's physics step (the specification is sim/plant.py).", -1,
    module_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__plant(void)
{
    if (PyType_Ready(&PlantStateType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL) return NULL;
    Py_INCREF(&PlantStateType);
    if (PyModule_AddObject(m, "PlantState", (PyObject *)&PlantStateType) < 0) {
        Py_DECREF(&PlantStateType);
        Py_DECREF(m);
        return NULL;
    }
    if (PyModule_AddIntConstant(m, "CFG_HEAD", CFG_HEAD) < 0 ||
        PyModule_AddIntConstant(m, "COEF_LEN", COEF_LEN) < 0 ||
        PyModule_AddIntConstant(m, "MAT_ROW", MAT_ROW) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
