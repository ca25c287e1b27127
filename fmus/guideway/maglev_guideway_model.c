/* Equations of the guideway: the C twin of fmus/guideway/maglev_guideway_model.py.
 *
 * The functions carry the names of the Python functions they mirror and do the same operations
 * in the same order where the Python writes them out element-wise (the derived values, the RK4
 * stages, the spline pieces, the fade-in), so those agree bit for bit. The sums over points and
 * modes (numpy's matrix products through BLAS in the Python) are plain loops here, and the mode
 * shapes of the higher modes come from the first's by angle addition (point_shapes), so the
 * modal loads and the girder deflections agree to rounding (~1e-15 relative).
 *
 * The spline is scipy's CubicSpline(bc_type="natural") computed here from the samples: the
 * same tridiagonal system for the slopes at the samples, solved as LAPACK's dgtsv solves it
 * (scipy's solve_banded), and the same piece coefficients as CubicHermiteSpline.
 */
#include "maglev_guideway_model.h"

#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "maglev_fmu_support.h" /* fmu_repr_float, fmu_repr_str */

/* --- messages ------------------------------------------------------------------------------ */
void add_problem(Problems *problems, const char *fmt, ...) {
    if (problems->n >= MAX_PROBLEMS) return;
    va_list args;
    va_start(args, fmt);
    vsnprintf(problems->text[problems->n], PROBLEM_CHARS, fmt, args);
    va_end(args);
    problems->n++;
}

/* --- parameters ------------------------------------------------------------------------------ */
/* Table 4 of the paper: deflection ratio -> (mass per length [t/m], first frequency [Hz]). */
static const struct {
    int ratio;
    double mass_t_m, f1_hz;
} DEFLECTION_RATIO_TABLE[] = {
    {500, 2.25, 2.56},  {1000, 2.59, 3.38}, {1500, 2.84, 3.95}, {2000, 3.04, 4.41},
    {2500, 3.21, 4.80}, {3000, 3.36, 5.13}, {3500, 3.50, 5.61}, {4000, 3.62, 5.90},
};
#define N_RATIOS (sizeof DEFLECTION_RATIO_TABLE / sizeof DEFLECTION_RATIO_TABLE[0])

int from_deflection_ratio(int ratio, double *mass_per_length_kg_m, double *first_frequency_hz, char *err, size_t size) {
    for (size_t i = 0; i < N_RATIOS; i++) {
        if (DEFLECTION_RATIO_TABLE[i].ratio == ratio) {
            *mass_per_length_kg_m = DEFLECTION_RATIO_TABLE[i].mass_t_m * 1000.0;
            *first_frequency_hz = DEFLECTION_RATIO_TABLE[i].f1_hz;
            return 0;
        }
    }
    snprintf(err, size, "deflection ratio %d is not in Table 4: use one of [500, 1000, 1500, 2000, 2500, 3000, 3500, 4000]",
             ratio);
    return -1;
}

void check_params(const GuidewayParams *p, Problems *problems) {
    const struct {
        const char *name;
        double value;
    } positive[] = {
        {"span_length_m", p->span_length_m},
        {"mass_per_length_kg_m", p->mass_per_length_kg_m},
        {"first_frequency_hz", p->first_frequency_hz},
    };
    char value[40];
    for (int i = 0; i < 3; i++) {
        if (!(isfinite(positive[i].value) && positive[i].value > 0)) {
            fmu_repr_float(positive[i].value, value, sizeof value);
            add_problem(problems, "%s = %s must be a finite number > 0", positive[i].name, value);
        }
    }
    if (!(isfinite(p->damping_ratio) && 0 <= p->damping_ratio && p->damping_ratio < 1)) {
        fmu_repr_float(p->damping_ratio, value, sizeof value);
        add_problem(problems, "damping_ratio = %s must be in [0, 1)", value);
    }
    if (p->n_spans < 1) add_problem(problems, "n_spans = %d must be a whole number >= 1", p->n_spans);
    if (p->n_modes < 1) add_problem(problems, "n_modes = %d must be a whole number >= 1", p->n_modes);
    if (!(0 <= p->monitor_span && p->monitor_span < (p->n_spans > 1 ? p->n_spans : 1)))
        add_problem(problems, "monitor_span = %d must be a span index in [0, %d]", p->monitor_span, p->n_spans - 1);
}

void guideway_params_release(GuidewayParams *p) {
    free(p->wavenumbers);
    p->wavenumbers = p->omega = p->modal_damping = p->modal_stiffness = p->midspan_sine = p->midspan_curvature_shape = NULL;
}

int guideway_params_derive(GuidewayParams *p) {
    const double L = p->span_length_m, m = p->mass_per_length_kg_m;
    const int N = p->modes_active = p->rigid ? 0 : p->n_modes;
    guideway_params_release(p);
    const double stiffness_root = 2.0 * p->first_frequency_hz * (L * L) / GUIDEWAY_PI;
    p->bending_stiffness_nm2 = m * (stiffness_root * stiffness_root);
    p->shape_amplitude = sqrt(2.0 / (m * L));
    /* one block for the six arrays; at least one element so a rigid guideway has valid pointers */
    double *block = malloc((size_t)(6 * (N > 0 ? N : 1)) * sizeof(double));
    if (!block) return -1;
    p->wavenumbers = block;
    p->omega = block + N;
    p->modal_damping = block + 2 * N;
    p->modal_stiffness = block + 3 * N;
    p->midspan_sine = block + 4 * N;
    p->midspan_curvature_shape = block + 5 * N;
    const double root = sqrt(p->bending_stiffness_nm2 / m);
    for (int n = 0; n < N; n++) {
        const double k = (double)(n + 1) * GUIDEWAY_PI / L;
        p->wavenumbers[n] = k;
        p->omega[n] = k * k * root;
        p->modal_damping[n] = 2.0 * p->damping_ratio * p->omega[n];
        p->modal_stiffness[n] = p->omega[n] * p->omega[n];
        p->midspan_sine[n] = sin(k * L / 2);
        p->midspan_curvature_shape[n] = k * k * (p->shape_amplitude * p->midspan_sine[n]);
    }
    return 0;
}

/* --- the active spans ------------------------------------------------------------------------- */
int window_width(double extent_m, const GuidewayParams *p) {
    const double width = floor(extent_m / p->span_length_m) + 2;
    return width < (double)p->n_spans ? (int)width : p->n_spans;
}

int window_start(double x_min, int width, const GuidewayParams *p) {
    double first = floor(x_min / p->span_length_m);
    const double last = (double)(p->n_spans - width);
    if (first > last) first = last;
    if (first < 0) first = 0;
    return (int)first;
}

int active_spans(int lo, int width, const GuidewayParams *p, int *spans) {
    int n = 0;
    for (int s = lo; s < lo + width; s++) spans[n++] = s;
    if (p->modes_active && !(lo <= p->monitor_span && p->monitor_span < lo + width)) spans[n++] = p->monitor_span;
    return n;
}

/* The span holding x [m] (a point less than ahead_m before a support: the span beyond it) as a
 * double, and x's coordinate along it [m]; 0, or -1 off the girders. */
static int locate_point(double x, double ahead_m, const GuidewayParams *p, double *span_f, double *local) {
    *span_f = floor((x + ahead_m) / p->span_length_m);
    if (!(*span_f >= 0 && *span_f < (double)p->n_spans)) return -1;
    *local = x - *span_f * p->span_length_m;
    return 0;
}

/* The window column of span span_f: clip(span - lo, 0, width - 1). */
static int window_column(double span_f, int lo, int width) {
    double col = span_f - (double)lo;
    if (col > width - 1) col = width - 1;
    if (col < 0) col = 0;
    return (int)col;
}

/* phi_n = A sin(n a) (and, if dphi is not NULL, dphi_n = A k_n cos(n a)) of the modes n = 1..N
 * from sin a, cos a of the first mode's angle a = pi x_local / L, by the angle addition
 * sin((n+1) a) = sin(n a) cos a + cos(n a) sin a (and the same for cos): one sine and cosine
 * per point instead of one per mode, the hot spot of a step. The shapes differ from the
 * Python's sin(n pi x / L) by roundings only (a few ulp for the handful of modes a guideway
 * has), far inside the twins' 1e-9 of peak. */
static void mode_shapes(double sin_a, double cos_a, const GuidewayParams *p, double *phi, double *dphi) {
    const double amp = p->shape_amplitude * 1.0;
    double sin_na = sin_a, cos_na = cos_a;
    for (int n = 0; n < p->modes_active; n++) {
        phi[n] = amp * sin_na;
        if (dphi) dphi[n] = amp * p->wavenumbers[n] * cos_na;
        const double sin_next = sin_na * cos_a + cos_na * sin_a;
        cos_na = cos_na * cos_a - sin_na * sin_a;
        sin_na = sin_next;
    }
}

static void zero_shapes(int N, double *phi, double *dphi) { /* (A * 0) sin(...): off the girders */
    for (int n = 0; n < N; n++) phi[n] = 0.0;
    if (dphi)
        for (int n = 0; n < N; n++) dphi[n] = 0.0;
}

int point_shapes(double x, double ahead_m, int lo, int width, const GuidewayParams *p, double *phi, double *dphi) {
    double span_f, local;
    if (locate_point(x, ahead_m, p, &span_f, &local)) {
        zero_shapes(p->modes_active, phi, dphi);
        return -1;
    }
    const double a = local * p->wavenumbers[0];
    mode_shapes(sin(a), cos(a), p, phi, dphi);
    return window_column(span_f, lo, width);
}

/* A buffer of `count` elements of `size` bytes: buf itself if its capacity *cap suffices, else
 * buf grown (NULL if out of memory; buf is then still valid and still the caller's). */
static void *reserve(void *buf, size_t *cap, size_t count, size_t size) {
    if (count <= *cap && buf) return buf;
    void *grown = realloc(buf, (count ? count : 1) * size);
    if (grown) *cap = count;
    return grown;
}

/* field = reserve(field, cap, count) of its own element size, or return -1 from the caller */
#define RESERVE(field, cap, count)                                            \
    do {                                                                      \
        void *grown_ = reserve((field), &(cap), (count), sizeof *(field));   \
        if (!grown_) return -1;                                               \
        (field) = grown_;                                                     \
    } while (0)

/* --- the geometry of a step and of the output points ------------------------------------------------ */
void step_geometry_release(StepGeometry *g) {
    free(g->spans);
    free(g->tau);
    free(g->col);
    free(g->phi);
    free(g->turn);
    memset(g, 0, sizeof *g);
}

int step_geometry(const double *x0, int n_points, double speed_m_s, double dt, const GuidewayParams *p, int n_substeps,
                  StepGeometry *g) {
    const int N = p->modes_active;
    const size_t stages = 3 * (size_t)n_substeps, stage_points = stages * (size_t)n_points;
    RESERVE(g->spans, g->cap_spans, (size_t)p->n_spans + 1);
    RESERVE(g->tau, g->cap_tau, stages);
    RESERVE(g->col, g->cap_col, stage_points);
    RESERVE(g->phi, g->cap_shapes, stage_points * (size_t)N);
    RESERVE(g->turn, g->cap_turn, 2 * stages);
    g->n_points = n_points;
    g->n_substeps = n_substeps;
    g->modes = N;
    g->dt = dt;
    const double h = g->h = dt / n_substeps;
    /* StepGeometryBlock: the window that holds every point during the whole step */
    double x_min = n_points ? x0[0] : 0.0, x_max = x_min;
    for (int k = 1; k < n_points; k++) {
        if (x0[k] < x_min) x_min = x0[k];
        if (x0[k] > x_max) x_max = x0[k];
    }
    const double extent = x_max - x_min + fabs(speed_m_s) * dt;
    g->width = window_width(extent, p);
    const double x_end = x_min + speed_m_s * dt;
    g->lo = window_start(x_end < x_min ? x_end : x_min, g->width, p);
    g->n_active = active_spans(g->lo, g->width, p, g->spans);
    for (int n = 0; n < n_substeps; n++) { /* tau = n h + (0, h/2, h) */
        const double offsets[3] = {0.0, 0.5 * h, h};
        for (int s = 0; s < 3; s++) {
            const int stage = 3 * n + s;
            const double tau = g->tau[stage] = (double)n * h + offsets[s];
            const double turn = (N ? p->wavenumbers[0] : 0.0) * (speed_m_s * tau);
            g->turn[2 * stage] = stage ? sin(turn) : 0.0;
            g->turn[2 * stage + 1] = stage ? cos(turn) : 1.0;
        }
    }
    /* A point keeps its span over most steps: its first mode's angle at a stage time is then
     * its angle at the step's start plus pi V tau / L, the same for every point, so one sine and
     * cosine per point and one per stage time replace one per point and stage (angle addition:
     * roundings only). A point at another span then (past a support, off the girders) is
     * located anew. */
    const double k1 = N ? p->wavenumbers[0] : 0.0;
    for (int k = 0; k < n_points; k++) {
        double span0, local0, sin0 = 0.0, cos0 = 1.0;
        const int on0 = locate_point(x0[k], 0.0, p, &span0, &local0) == 0;
        if (on0) {
            sin0 = sin(k1 * local0);
            cos0 = cos(k1 * local0);
        }
        for (int stage = 0; stage < (int)stages; stage++) {
            const double tau = g->tau[stage];
            const size_t at = (size_t)stage * (size_t)n_points + (size_t)k;
            double *phi = g->phi + at * (size_t)N, span_f, local;
            if (locate_point(x0[k] + speed_m_s * tau, 0.0, p, &span_f, &local)) {
                zero_shapes(N, phi, NULL);
                g->col[at] = -1;
                continue;
            }
            double sin_a, cos_a;
            if (on0 && span_f == span0) {
                const double sin_d = g->turn[2 * stage], cos_d = g->turn[2 * stage + 1];
                sin_a = sin0 * cos_d + cos0 * sin_d;
                cos_a = cos0 * cos_d - sin0 * sin_d;
            } else {
                sin_a = sin(k1 * local);
                cos_a = cos(k1 * local);
            }
            mode_shapes(sin_a, cos_a, p, phi, NULL);
            g->col[at] = window_column(span_f, g->lo, g->width);
        }
    }
    return 0;
}

void point_geometry_release(PointGeometry *g) {
    free(g->col);
    free(g->phi);
    free(g->zr);
    memset(g, 0, sizeof *g);
}

int point_geometry(const double *x, int n_points, const GuidewayParams *p, const Irregularity *irr, double ahead_m,
                   PointGeometry *g) {
    const int N = p->modes_active;
    const size_t points = (size_t)n_points;
    RESERVE(g->col, g->cap_col, points);
    RESERVE(g->zr, g->cap_zr, 2 * points);
    RESERVE(g->phi, g->cap_shapes, 2 * points * (size_t)N);
    g->n_points = n_points;
    g->modes = N;
    g->dphi = g->phi + points * (size_t)N;
    g->dzr = g->zr + points;
    g->lo = 0;
    g->width = 1;
    if (N && n_points) { /* the window of the rearmost point (window_start of x.min()) */
        double x_min = x[0], x_max = x[0];
        for (int k = 1; k < n_points; k++) {
            if (x[k] < x_min) x_min = x[k];
            if (x[k] > x_max) x_max = x[k];
        }
        g->width = window_width(x_max - x_min, p);
        g->lo = window_start(x_min, g->width, p);
    }
    for (int k = 0; k < n_points; k++) {
        irregularity_eval(irr, x[k], &g->zr[k], &g->dzr[k]);
        const size_t at = (size_t)k * (size_t)N;
        g->col[k] = N ? point_shapes(x[k], ahead_m, g->lo, g->width, p, g->phi + at, g->dphi + at) : -1;
    }
    return 0;
}

/* --- scratch room ------------------------------------------------------------------------------ */
void guideway_work_release(GuidewayWork *w) {
    free(w->q);
    memset(w, 0, sizeof *w);
}

int guideway_work_init(GuidewayWork *w, const GuidewayParams *p, int max_points) {
    guideway_work_release(w);
    const int N = p->modes_active;
    const size_t modes = (size_t)(p->n_spans + 1) * (size_t)N, points = (size_t)max_points;
    /* q, qd, load (3), damping, stiffness: 7 blocks of `modes`; the stage forces */
    w->q = malloc((7 * modes + points + 1) * sizeof(double));
    if (!w->q) return -1;
    w->cap_modes = modes;
    w->cap_points = points;
    w->qd = w->q + modes;
    w->load = w->qd + modes;
    w->damping = w->load + 3 * modes;
    w->stiffness = w->damping + modes;
    w->force = w->stiffness + modes;
    for (int s = 0; s <= p->n_spans; s++) /* active_constants: the same for every span */
        for (int n = 0; n < N; n++) {
            w->damping[s * N + n] = p->modal_damping[n];
            w->stiffness[s * N + n] = p->modal_stiffness[n];
        }
    return 0;
}

/* --- modal dynamics ---------------------------------------------------------------------------- */
/* modal_rates of one mode (the RK4 below runs mode by mode) */
static double modal_rate(double q, double qd, double modal_load, double damping, double stiffness) {
    return modal_load - damping * qd - stiffness * q;
}

void modal_rates(int n, const double *q, const double *qd, const double *modal_load, const double *damping,
                 const double *stiffness, double *qdd) {
    for (int j = 0; j < n; j++) qdd[j] = modal_rate(q[j], qd[j], modal_load[j], damping[j], stiffness[j]);
}

void modal_force(const int *col, const double *phi, const double *force, int n_points, int modes, double *load) {
    for (int k = 0; k < n_points; k++) {
        if (col[k] < 0) continue; /* zero shapes: adds nothing */
        double *column = load + col[k] * modes;
        const double *shape = phi + (size_t)k * (size_t)modes;
        for (int n = 0; n < modes; n++) column[n] += force[k] * shape[n];
    }
}

/* The modal loads (active_modal_force) at stage `stage` of g: the loads force + force_rate*tau
 * on the points' shapes there. */
static void stage_load(const StepGeometry *g, int stage, const double *force, const double *force_rate,
                       GuidewayWork *w, double *load, int n_load) {
    const double tau = g->tau[stage];
    for (int j = 0; j < n_load; j++) load[j] = 0.0;
    for (int k = 0; k < g->n_points; k++) w->force[k] = force[k] + force_rate[k] * tau;
    const size_t at = (size_t)stage * (size_t)g->n_points;
    modal_force(g->col + at, g->phi + at * (size_t)g->modes, w->force, g->n_points, g->modes, load);
}

void advance(double *q, double *qd, const StepGeometry *g, const double *force, const double *force_rate,
             const GuidewayParams *p, GuidewayWork *w) {
    const int N = p->modes_active;
    if (!N) return; /* a rigid guideway has no modes to integrate */
    const int n_active = g->n_active, M = n_active * N;
    double *qa = w->q, *qda = w->qd;
    for (int a = 0; a < n_active; a++) {
        memcpy(qa + a * N, q + (size_t)g->spans[a] * N, (size_t)N * sizeof(double));
        memcpy(qda + a * N, qd + (size_t)g->spans[a] * N, (size_t)N * sizeof(double));
    }
    double *load0 = w->load, *load1 = w->load + M, *load2 = w->load + 2 * M;
    const double *damping = w->damping, *stiffness = w->stiffness;
    const double h = g->h, half = 0.5 * h, sixth = h / 6.0;
    for (int n = 0; n < g->n_substeps; n++) {
        stage_load(g, 3 * n, force, force_rate, w, load0, M);
        stage_load(g, 3 * n + 1, force, force_rate, w, load1, M);
        stage_load(g, 3 * n + 2, force, force_rate, w, load2, M);
        /* advance_kernel's stages, mode by mode (the modes are coupled through the loads only) */
        for (int j = 0; j < M; j++) {
            const double q1 = qa[j], v1 = qda[j], c = damping[j], k = stiffness[j];
            const double a1 = v1, b1 = modal_rate(q1, v1, load0[j], c, k);
            const double q2 = q1 + half * a1, v2 = v1 + half * b1;
            const double a2 = v2, b2 = modal_rate(q2, v2, load1[j], c, k);
            const double q3 = q1 + half * a2, v3 = v1 + half * b2;
            const double a3 = v3, b3 = modal_rate(q3, v3, load1[j], c, k); /* the midpoint loads again */
            const double q4 = q1 + h * a3, v4 = v1 + h * b3;
            const double a4 = v4, b4 = modal_rate(q4, v4, load2[j], c, k);
            qa[j] = q1 + sixth * (a1 + 2 * a2 + 2 * a3 + a4);
            qda[j] = v1 + sixth * (b1 + 2 * b2 + 2 * b3 + b4);
        }
    }
    for (int a = 0; a < n_active; a++) {
        memcpy(q + (size_t)g->spans[a] * N, qa + a * N, (size_t)N * sizeof(double));
        memcpy(qd + (size_t)g->spans[a] * N, qda + a * N, (size_t)N * sizeof(double));
    }
}

/* --- the surface and the midspan ------------------------------------------------------------------ */
void active_surface(const PointGeometry *g, const double *q, const double *qd, double speed_m_s, double *w, double *wdot,
                    double *deflection) {
    const int N = g->modes;
    for (int k = 0; k < g->n_points; k++) {
        const double zr = g->zr[k], dzr = g->dzr[k];
        double vg = 0.0;
        if (!N) { /* surface() of a rigid guideway: the irregularity alone */
            if (w) w[k] = zr;
            if (wdot) wdot[k] = speed_m_s * dzr;
        } else { /* surface_kernel: phi q, phi qd + V dphi q (zero shapes off the girders) */
            double vgd = 0.0;
            if (g->col[k] >= 0) {
                const size_t span = (size_t)(g->lo + g->col[k]) * (size_t)N;
                const double *phi = g->phi + (size_t)k * N, *dphi = g->dphi + (size_t)k * N;
                double phi_qd = 0.0, dphi_q = 0.0;
                for (int n = 0; n < N; n++) {
                    vg += phi[n] * q[span + n];
                    phi_qd += phi[n] * qd[span + n];
                    dphi_q += dphi[n] * q[span + n];
                }
                vgd = phi_qd + speed_m_s * dphi_q;
            }
            if (w) w[k] = vg + zr;
            if (wdot) wdot[k] = vgd + speed_m_s * dzr;
        }
        if (deflection) deflection[k] = vg;
    }
}

void midspan_values(const double *q_span, const GuidewayParams *p, double *deflection, double *moment) {
    double sine = 0.0, curvature = 0.0;
    for (int n = 0; n < p->modes_active; n++) {
        sine += q_span[n] * p->midspan_sine[n];
        curvature += q_span[n] * p->midspan_curvature_shape[n];
    }
    *deflection = p->modes_active ? sine * p->shape_amplitude : 0.0;
    *moment = p->modes_active ? p->bending_stiffness_nm2 * curvature : 0.0;
}

/* --- surface irregularity --------------------------------------------------------------------------- */
/* LAPACK's dgtsv for one right-hand side, the solver of scipy's solve_banded for a tridiagonal
 * system: Gaussian elimination with partial pivoting, in the reference implementation's order
 * (so the spline's slopes are scipy's to the last bit where the LAPACK is the reference one).
 * dl, du (n-1) and d (n) are overwritten; b becomes the solution. 0, or the singular row. */
static int gtsv(int n, double *dl, double *d, double *du, double *b) {
    for (int i = 0; i < n - 2; i++) {
        if (fabs(d[i]) >= fabs(dl[i])) {
            if (d[i] == 0.0) return i + 1;
            const double fact = dl[i] / d[i];
            d[i + 1] = d[i + 1] - fact * du[i];
            b[i + 1] = b[i + 1] - fact * b[i];
            dl[i] = 0.0;
        } else { /* interchange rows i and i+1; dl[i] becomes the second superdiagonal */
            const double fact = d[i] / dl[i];
            d[i] = dl[i];
            double temp = d[i + 1];
            d[i + 1] = du[i] - fact * temp;
            dl[i] = du[i + 1];
            du[i + 1] = -fact * dl[i];
            du[i] = temp;
            temp = b[i];
            b[i] = b[i + 1];
            b[i + 1] = temp - fact * b[i + 1];
        }
    }
    if (n > 1) {
        const int i = n - 2;
        if (fabs(d[i]) >= fabs(dl[i])) {
            if (d[i] == 0.0) return i + 1;
            const double fact = dl[i] / d[i];
            d[i + 1] = d[i + 1] - fact * du[i];
            b[i + 1] = b[i + 1] - fact * b[i];
        } else {
            const double fact = d[i] / dl[i];
            d[i] = dl[i];
            double temp = d[i + 1];
            d[i + 1] = du[i] - fact * temp;
            du[i] = temp;
            temp = b[i];
            b[i] = b[i + 1];
            b[i + 1] = temp - fact * b[i + 1];
        }
    }
    if (d[n - 1] == 0.0) return n;
    b[n - 1] = b[n - 1] / d[n - 1];
    if (n > 1) b[n - 2] = (b[n - 2] - du[n - 2] * b[n - 1]) / d[n - 2];
    for (int i = n - 3; i >= 0; i--) b[i] = (b[i] - du[i] * b[i + 1] - dl[i] * b[i + 2]) / d[i];
    return 0;
}

void irregularity_release(Irregularity *irr) {
    free(irr->x_m);
    free(irr->coef);
    irr->x_m = irr->coef = irr->dcoef = NULL;
    irr->n = 0;
}

int irregularity_init(Irregularity *irr, const double *x_m, const double *z_m, int n, double scale, double fade_in_m,
                      double start_m, char *err, size_t size) {
    irregularity_release(irr);
    irr->scale = scale;
    irr->fade_in_m = fade_in_m;
    irr->start_m = start_m;
    if (n < 2) {
        snprintf(err, size, "`x` must contain at least 2 elements.");
        return -1;
    }
    const int pieces = n - 1;
    double *x = malloc((size_t)n * sizeof(double));
    double *coef = malloc((size_t)pieces * 7 * sizeof(double)); /* the pieces (4) and the slope's (3) */
    double *work = malloc((size_t)(7 * n) * sizeof(double));    /* y, dx, slope, and the system */
    if (!x || !coef || !work) {
        free(x);
        free(coef);
        free(work);
        snprintf(err, size, "out of memory for the profile's spline (%d samples)", n);
        return -1;
    }
    double *y = work, *dx = work + n, *slope = work + 2 * n;
    double *lower = work + 3 * n, *diag = work + 4 * n, *upper = work + 5 * n, *b = work + 6 * n;
    int finite_x = 1, finite_y = 1, increasing = 1;
    for (int i = 0; i < n; i++) {
        x[i] = x_m[i];
        y[i] = z_m[i] * scale;
        finite_x &= isfinite(x[i]) != 0;
        finite_y &= isfinite(y[i]) != 0;
    }
    for (int i = 0; i < pieces; i++) {
        dx[i] = x[i + 1] - x[i];
        increasing &= dx[i] > 0;
    }
    /* scipy's prepare_input checks, in its order and with its texts */
    const char *problem = !finite_x     ? "`x` must contain only finite values."
                          : !finite_y   ? "`y` must contain only finite values."
                          : !increasing ? "`x` must be strictly increasing sequence."
                                        : NULL;
    if (problem) {
        free(x);
        free(coef);
        free(work);
        snprintf(err, size, "%s", problem);
        return -1;
    }
    for (int i = 0; i < pieces; i++) slope[i] = (y[i + 1] - y[i]) / dx[i];
    /* CubicSpline: the slopes s at the samples from the tridiagonal system (diag A[1], upper
     * A[0, 1:], lower A[2, :-1]), natural ends: bc (2, 0) gives A[1,0] = 2 dx0, A[0,1] = dx0,
     * b0 = -0.5*0*dx0^2 + 3 (y1 - y0) = 3 (y1 - y0), and the same at the other end */
    diag[0] = 2 * dx[0];
    upper[0] = dx[0];
    b[0] = 3 * (y[1] - y[0]);
    for (int i = 1; i < n - 1; i++) {
        diag[i] = 2 * (dx[i - 1] + dx[i]);
        upper[i] = dx[i - 1];
        lower[i - 1] = dx[i];
        b[i] = 3 * (dx[i] * slope[i - 1] + dx[i - 1] * slope[i]);
    }
    lower[n - 2] = dx[n - 2];
    diag[n - 1] = 2 * dx[n - 2];
    b[n - 1] = 3 * (y[n - 1] - y[n - 2]);
    if (gtsv(n, lower, diag, upper, b)) {
        free(x);
        free(coef);
        free(work);
        snprintf(err, size, "singular matrix");
        return -1;
    }
    /* CubicHermiteSpline's pieces from the slopes s = b; stored piece by piece: coef[4 i + k] is
     * PPoly.c[k, i] (highest power first), dcoef[3 i + k] the slope's (PPoly.derivative: c * (3, 2, 1)) */
    double *dcoef = coef + 4 * (size_t)pieces;
    for (int i = 0; i < pieces; i++) {
        const double t = (b[i] + b[i + 1] - 2 * slope[i]) / dx[i];
        double *c = coef + 4 * i, *dc = dcoef + 3 * i;
        c[0] = t / dx[i];
        c[1] = (slope[i] - b[i]) / dx[i] - t;
        c[2] = b[i];
        c[3] = y[i];
        dc[0] = c[0] * 3.0;
        dc[1] = c[1] * 2.0;
        dc[2] = c[2] * 1.0;
    }
    free(work);
    irr->n = n;
    irr->x_m = x;
    irr->coef = coef;
    irr->dcoef = dcoef;
    return 0;
}

int irregularity_none(Irregularity *irr) {
    static const double x[4] = {0.0, 1.0, 2.0, 3.0}, z[4] = {0.0, 0.0, 0.0, 0.0};
    char err[128];
    /* Irregularity.none(): fade_in_m keeps its default, 10 m (it fades zeros) */
    return irregularity_init(irr, x, z, 4, 0.0, 10.0, 0.0, err, sizeof err);
}

double irregularity_end_m(const Irregularity *irr) { return irr->x_m[irr->n - 1]; }

void irregularity_eval(const Irregularity *irr, double x, double *z, double *dz) {
    const double *breaks = irr->x_m;
    const double lo = breaks[0], hi = breaks[irr->n - 1];
    if (!(x >= (irr->start_m > lo ? irr->start_m : lo) && x <= hi)) { /* np.where(inside, ..., 0.0) */
        *z = *dz = 0.0;
        return;
    }
    /* the piece breaks[k] <= x < breaks[k+1], x = hi in the last one (PPoly's find_interval) */
    int a = 0, b = irr->n - 2;
    while (a < b) {
        const int mid = (a + b + 1) / 2;
        if (x >= breaks[mid]) a = mid;
        else b = mid - 1;
    }
    const double s = x - breaks[a], s2 = s * s;
    const double *c = irr->coef + 4 * a, *dc = irr->dcoef + 3 * a;
    double zz = c[3] + c[2] * s + c[1] * s2 + c[0] * (s2 * s);
    double dzz = dc[2] + dc[1] * s + dc[0] * s2;
    if (irr->fade_in_m > 0) {
        double u = (x - irr->start_m) / irr->fade_in_m;
        if (u < 1.0) { /* beyond the fade-in the factor is 1 and its slope 0 exactly */
            if (u < 0.0) u = 0.0;
            const double fade = 0.5 * (1.0 - cos(GUIDEWAY_PI * u));
            const double dfade = (u > 0 && u < 1) ? 0.5 * GUIDEWAY_PI / irr->fade_in_m * sin(GUIDEWAY_PI * u) : 0.0;
            const double z0 = zz;
            zz = z0 * fade;
            dzz = dzz * fade + z0 * dfade;
        }
    }
    *z = zz;
    *dz = dzz;
}

/* --- reading a profile --------------------------------------------------------------------------- */
/* str(Path(path)) of a POSIX path: repeated and trailing slashes and "." components dropped. */
static void path_str(const char *path, char *out, size_t size) {
    size_t k = 0;
    const char *c = path;
    if (size == 0) return;
    if (c[0] == '/') { /* exactly two leading slashes stay (POSIX), one or three or more are one */
        int slashes = 0;
        while (c[slashes] == '/') slashes++;
        if (slashes == 2 && k + 2 < size) out[k++] = '/';
        if (k + 1 < size) out[k++] = '/';
        c += slashes;
    }
    const size_t root = k;
    while (*c) {
        const char *end = c;
        while (*end && *end != '/') end++;
        const size_t len = (size_t)(end - c);
        if (len && !(len == 1 && c[0] == '.')) {
            if (k > root && k + 1 < size) out[k++] = '/';
            for (size_t i = 0; i < len && k + 1 < size; i++) out[k++] = c[i];
        }
        c = *end ? end + 1 : end;
    }
    if (k == 0 && k + 1 < size) out[k++] = '.';
    out[k] = '\0';
}

/* Python's float() of a str: surrounding whitespace, an optional sign, digits with single
 * underscores between them, "inf", "infinity", "nan" in any case. 1 and *value, or 0. */
static int py_float(const char *text, double *value) {
    const char *s = text, *end = text + strlen(text);
    while (s < end && isspace((unsigned char)*s)) s++;
    while (end > s && isspace((unsigned char)end[-1])) end--;
    if (s == end) return 0;
    char clean[128];
    size_t k = 0;
    const char *c = s;
    int negative = 0;
    if (*c == '+' || *c == '-') negative = *c++ == '-';
    const size_t rest = (size_t)(end - c);
    char word[9] = {0};
    if (rest <= 8) {
        for (size_t i = 0; i < rest; i++) word[i] = (char)tolower((unsigned char)c[i]);
        if (strcmp(word, "inf") == 0 || strcmp(word, "infinity") == 0) {
            *value = negative ? -HUGE_VAL : HUGE_VAL;
            return 1;
        }
        if (strcmp(word, "nan") == 0) {
            *value = NAN;
            return 1;
        }
    }
    if (negative) clean[k++] = '-';
    /* digitpart ["." [digitpart]] | "." digitpart, then [e [sign] digitpart] */
    int digits = 0, after_digit = 0;
    for (; c < end && k + 1 < sizeof clean; c++) {
        if (isdigit((unsigned char)*c)) {
            clean[k++] = *c;
            digits++;
            after_digit = 1;
        } else if (*c == '_' && after_digit && c + 1 < end && isdigit((unsigned char)c[1])) {
            after_digit = 0;
        } else {
            break;
        }
    }
    int mantissa_digits = digits;
    if (c < end && *c == '.') {
        clean[k++] = *c++;
        after_digit = 0;
        for (; c < end && k + 1 < sizeof clean; c++) {
            if (isdigit((unsigned char)*c)) {
                clean[k++] = *c;
                mantissa_digits++;
                after_digit = 1;
            } else if (*c == '_' && after_digit && c + 1 < end && isdigit((unsigned char)c[1])) {
                after_digit = 0;
            } else {
                break;
            }
        }
        /* "1._5" is not a float, nor "._5": an underscore needs a digit on both sides */
    }
    if (!mantissa_digits) return 0;
    if (c < end && (*c == 'e' || *c == 'E')) {
        clean[k++] = *c++;
        if (c < end && (*c == '+' || *c == '-')) clean[k++] = *c++;
        int exp_digits = 0;
        after_digit = 0;
        for (; c < end && k + 1 < sizeof clean; c++) {
            if (isdigit((unsigned char)*c)) {
                clean[k++] = *c;
                exp_digits++;
                after_digit = 1;
            } else if (*c == '_' && after_digit && c + 1 < end && isdigit((unsigned char)c[1])) {
                after_digit = 0;
            } else {
                break;
            }
        }
        if (!exp_digits) return 0;
    }
    if (c != end) return 0;
    clean[k] = '\0';
    *value = strtod(clean, NULL);
    return 1;
}

/* The rows of a CSV text as Python's csv.reader (excel dialect) splits them: fields separated
 * by ',', '"'-quoted fields with "" for a quote, records ending at \n, \r or \r\n. Fields are
 * NUL-terminated in place in `text` (which the caller owns); row r has fields
 * field[row_first[r] .. row_first[r] + row_count[r] - 1]. */
typedef struct {
    char **field;
    int *row_first, *row_count;
    int n_fields, n_rows, cap_fields, cap_rows;
} CsvRows;

static int csv_push_field(CsvRows *t, char *start) {
    if (t->n_fields == t->cap_fields) {
        int cap = t->cap_fields ? 2 * t->cap_fields : 256;
        char **field = realloc(t->field, (size_t)cap * sizeof *field);
        if (!field) return 0;
        t->field = field;
        t->cap_fields = cap;
    }
    t->field[t->n_fields++] = start;
    t->row_count[t->n_rows]++;
    return 1;
}

static int csv_begin_row(CsvRows *t) {
    if (t->n_rows + 1 >= t->cap_rows) { /* room for this row and the one it may open */
        int cap = t->cap_rows ? 2 * t->cap_rows : 256;
        int *first = realloc(t->row_first, (size_t)cap * sizeof(int));
        if (!first) return 0;
        t->row_first = first;
        int *count = realloc(t->row_count, (size_t)cap * sizeof(int));
        if (!count) return 0;
        t->row_count = count;
        t->cap_rows = cap;
    }
    t->row_first[t->n_rows] = t->n_fields;
    t->row_count[t->n_rows] = 0;
    return 1;
}

static void csv_free(CsvRows *t) {
    free(t->field);
    free(t->row_first);
    free(t->row_count);
}

static int csv_split(char *text, size_t length, CsvRows *t) {
    enum { START_RECORD, START_FIELD, IN_FIELD, IN_QUOTED, QUOTE_IN_QUOTED } state = START_RECORD;
    char *in = text, *end = text + length, *out = text, *field = text;
    memset(t, 0, sizeof *t);
    if (!csv_begin_row(t)) return 0;
    for (;; in++) {
        const int eol = in == end || *in == '\n' || *in == '\r';
        const char c = in < end ? *in : '\0';
        if (state == START_RECORD) {
            if (in == end) break;
            if (eol) { /* an empty line: a record with no field */
                if (c == '\r' && in + 1 < end && in[1] == '\n') in++;
                t->n_rows++;
                if (!csv_begin_row(t)) return 0;
                continue;
            }
            state = START_FIELD;
        }
        if (state == IN_QUOTED) {
            if (in == end) { /* unexpected end of data: the field is saved (strict = False) */
                *out++ = '\0';
                if (!csv_push_field(t, field)) return 0;
                t->n_rows++;
                break;
            }
            if (c == '"') state = QUOTE_IN_QUOTED;
            else *out++ = c;
            continue;
        }
        if (state == QUOTE_IN_QUOTED && c == '"' && in < end) {
            *out++ = '"';
            state = IN_QUOTED;
            continue;
        }
        if (state == START_FIELD && c == '"' && in < end) {
            field = out;
            state = IN_QUOTED;
            continue;
        }
        if (state == START_FIELD) field = out;
        if (eol || c == ',') {
            *out++ = '\0';
            if (!csv_push_field(t, field)) return 0;
            if (eol) {
                t->n_rows++;
                if (in == end) break;
                if (c == '\r' && in + 1 < end && in[1] == '\n') in++;
                if (!csv_begin_row(t)) return 0;
                state = START_RECORD;
            } else {
                state = START_FIELD;
            }
            continue;
        }
        *out++ = c; /* in a field, or a character after a closing quote (strict = False) */
        state = IN_FIELD;
    }
    return 1;
}

static int read_all(const char *path, char **text, size_t *length) {
    FILE *f = fopen(path, "rb");
    if (!f) return 0;
    size_t cap = 65536, n = 0;
    char *buf = malloc(cap + 1);
    while (buf) {
        n += fread(buf + n, 1, cap - n, f);
        if (ferror(f)) break; /* a folder, or unreadable: not a file Python would read */
        if (n < cap) {
            fclose(f);
            buf[n] = '\0';
            *text = buf;
            *length = n;
            return 1;
        }
        char *more = realloc(buf, 2 * cap + 1);
        if (!more) break;
        buf = more;
        cap *= 2;
    }
    free(buf);
    fclose(f);
    return 0;
}

int read_profile_csv(const char *path, double **x_m, double **z_m, int *n, char *err, size_t size) {
    char shown[1024], quoted[2100];
    path_str(path, shown, sizeof shown);
    fmu_repr_str(shown, quoted, sizeof quoted);
    *x_m = *z_m = NULL;
    *n = 0;
    char *text = NULL;
    size_t length = 0;
    if (!read_all(path, &text, &length)) {
        snprintf(err, size, "profile file %s does not exist", quoted);
        return -1;
    }
    CsvRows t;
    if (!csv_split(text, length, &t)) {
        csv_free(&t);
        free(text);
        snprintf(err, size, "profile file %s: out of memory", quoted);
        return -1;
    }
    /* the rows that count: not empty, not a comment */
    int *rows = malloc((size_t)(t.n_rows + 1) * sizeof(int)), n_rows = 0;
    if (!rows) {
        csv_free(&t);
        free(text);
        snprintf(err, size, "profile file %s: out of memory", quoted);
        return -1;
    }
    for (int r = 0; r < t.n_rows; r++) {
        if (t.row_count[r] == 0) continue;
        const char *first = t.field[t.row_first[r]];
        while (isspace((unsigned char)*first)) first++;
        if (*first == '#') continue;
        rows[n_rows++] = r;
    }
    int status = -1, ix = -1, iz_mm = -1, iz_m = -1;
    double *x = NULL, *z = NULL;
    if (n_rows == 0) {
        snprintf(err, size, "profile file %s is empty", quoted);
        goto done;
    }
    /* the header, stripped */
    char **header = t.field + t.row_first[rows[0]];
    const int n_header = t.row_count[rows[0]];
    for (int i = 0; i < n_header; i++) {
        char *h = header[i], *e = h + strlen(h);
        while (isspace((unsigned char)*h)) h++;
        while (e > h && isspace((unsigned char)e[-1])) e--;
        *e = '\0';
        header[i] = h;
        if (ix < 0 && strcmp(h, "x_m") == 0) ix = i;
        if (iz_mm < 0 && strcmp(h, "z_r_mm") == 0) iz_mm = i;
        if (iz_m < 0 && strcmp(h, "z_r_m") == 0) iz_m = i;
    }
    if (ix < 0 || (iz_mm < 0 && iz_m < 0)) {
        int k = snprintf(err, size, "profile file %s: header [", quoted);
        for (int i = 0; i < n_header && k >= 0 && (size_t)k < size; i++) {
            char item[1024];
            fmu_repr_str(header[i], item, sizeof item);
            k += snprintf(err + k, size - (size_t)k, "%s%s", i ? ", " : "", item);
        }
        if (k >= 0 && (size_t)k < size)
            snprintf(err + k, size - (size_t)k, "] must have columns 'x_m' and 'z_r_mm' (or 'z_r_m')");
        goto done;
    }
    const int iz = iz_mm >= 0 ? iz_mm : iz_m;
    const double scale = iz_mm >= 0 ? 1e-3 : 1.0;
    const int n_data = n_rows - 1;
    x = malloc((size_t)(n_data > 0 ? n_data : 1) * sizeof(double));
    z = malloc((size_t)(n_data > 0 ? n_data : 1) * sizeof(double));
    if (!x || !z) {
        snprintf(err, size, "profile file %s: out of memory", quoted);
        goto done;
    }
    for (int i = 0; i < n_data; i++) {
        const int r = rows[i + 1];
        char *const *field = t.field + t.row_first[r];
        const int count = t.row_count[r];
        const int columns[2] = {ix, iz};
        double values[2];
        for (int j = 0; j < 2; j++) {
            if (columns[j] >= count) {
                snprintf(err, size, "profile file %s: not a number table (list index out of range)", quoted);
                goto done;
            }
            if (!py_float(field[columns[j]], &values[j])) {
                char item[1024];
                fmu_repr_str(field[columns[j]], item, sizeof item);
                snprintf(err, size, "profile file %s: not a number table (could not convert string to float: %s)", quoted,
                         item);
                goto done;
            }
        }
        x[i] = values[0];
        z[i] = values[1];
    }
    if (n_data < 4) {
        snprintf(err, size, "profile file %s needs at least 4 samples, has %d", quoted, n_data);
        goto done;
    }
    int finite = 1;
    for (int i = 0; i < n_data; i++) {
        z[i] = z[i] * scale;
        finite &= isfinite(x[i]) && isfinite(z[i]);
    }
    if (!finite) {
        snprintf(err, size, "profile file %s has non-finite values", quoted);
        goto done;
    }
    for (int i = 0; i + 1 < n_data; i++) {
        if (x[i + 1] - x[i] <= 0) {
            snprintf(err, size, "profile file %s: x_m must increase strictly", quoted);
            goto done;
        }
    }
    *x_m = x;
    *z_m = z;
    *n = n_data;
    x = z = NULL;
    status = 0;
done:
    free(x);
    free(z);
    free(rows);
    csv_free(&t);
    free(text);
    return status;
}
