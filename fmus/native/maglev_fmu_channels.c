/* The controller FMUs' eight linear channels: their algebra and the ChannelController FMU logic.
 *
 * The C twin of fmus/maglev_fmu_channels.py (module functions, then class ChannelController as
 * the layer's model_* functions). The matrix exponential is scipy.linalg.expm's algorithm
 * (scipy/linalg/_matfuncs.py and _matfuncs_expm.c: Al-Mohy and Higham 2009), so that the step
 * matrices agree with the Python FMU's to rounding. Linked with the layer and one controller
 * model file, which provides channel_model().
 */
#include "maglev_fmu_channels.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "maglev_fmu_support.h"

/* --- parameter problems ------------------------------------------------------------------- */
static int is_listed(const char *name, const char *const *names)
{
    for (; names && *names; names++)
        if (strcmp(*names, name) == 0) return 1;
    return 0;
}

int channel_parameter_problems(const char *const *names, const double *values, int n_values,
                               const char *const *time_constants, const char *gains_reason, ProblemSink sink,
                               void *ctx)
{
    char text[256], repr[40];
    int i, problems = 0;

    for (i = 0; i < n_values; i++) {
        fmu_repr_float(values[i], repr, sizeof repr);
        text[0] = '\0';
        if (!isfinite(values[i]))
            snprintf(text, sizeof text, "%s = %s must be finite", names[i], repr);
        else if (is_listed(names[i], time_constants)) {
            if (values[i] <= 0) snprintf(text, sizeof text, "%s = %s is a time constant and must be > 0 s", names[i], repr);
        } else if (gains_reason && gains_reason[0] && values[i] < 0)
            snprintf(text, sizeof text, "%s = %s must be >= 0 (%s)", names[i], repr, gains_reason);
        if (text[0]) {
            sink(ctx, text);
            problems++;
        }
    }
    return problems;
}

/* --- channel algebra ---------------------------------------------------------------------- */
void measurements(const double *acc, const double *gap, Measurements y)
{
    for (int c = 0; c < N_CHANNELS; c++) {
        y[c][0] = acc[c];
        y[c][1] = gap[c];
    }
}

/* voltage deviation of each channel [V]: x @ C + y @ D */
void voltage(ChannelStates x, Measurements y, const StateSpace *ss, double *v)
{
    for (int c = 0; c < N_CHANNELS; c++) {
        double xc = 0.0;
        for (int i = 0; i < ss->n; i++) xc += x[c][i] * ss->C[i];
        v[c] = xc + (y[c][0] * ss->D[0] + y[c][1] * ss->D[1]);
    }
}

/* state rates: x @ A^T + y @ B^T */
void derivatives(ChannelStates x, Measurements y, const StateSpace *ss, ChannelStates xdot)
{
    for (int c = 0; c < N_CHANNELS; c++)
        for (int i = 0; i < ss->n; i++) {
            double ax = 0.0;
            for (int j = 0; j < ss->n; j++) ax += x[c][j] * ss->A[i][j];
            xdot[c][i] = ax + (y[c][0] * ss->B[i][0] + y[c][1] * ss->B[i][1]);
        }
}

/* ChannelController._fused: (M, D, CB) with M = [C, A^T C], CB = B^T C */
void fuse_channel(const StateSpace *ss, Fused *fused)
{
    int n = ss->n;
    for (int i = 0; i < n; i++) {
        double atc = 0.0;
        for (int j = 0; j < n; j++) atc += ss->A[j][i] * ss->C[j];
        fused->M[i][0] = ss->C[i];
        fused->M[i][1] = atc;
    }
    for (int k = 0; k < N_MEASUREMENTS; k++) {
        double cb = 0.0;
        for (int j = 0; j < n; j++) cb += ss->B[j][k] * ss->C[j];
        fused->D[k] = ss->D[k];
        fused->CB[k] = cb;
    }
}

/* voltage() and its time derivative C (A x + B y) + D ydot of every channel, from one product x @ M */
void voltage_and_derivative(ChannelStates x, const double *acc, const double *gap, const double *acc_rate,
                            const double *gap_rate, const Fused *fused, int n, double *v, double *vdot)
{
    for (int c = 0; c < N_CHANNELS; c++) {
        double xv0 = 0.0, xv1 = 0.0;
        for (int i = 0; i < n; i++) {
            xv0 += x[c][i] * fused->M[i][0];
            xv1 += x[c][i] * fused->M[i][1];
        }
        v[c] = xv0 + acc[c] * fused->D[0] + gap[c] * fused->D[1];
        vdot[c] = xv1 + acc[c] * fused->CB[0] + gap[c] * fused->CB[1] + acc_rate[c] * fused->D[0] +
                  gap_rate[c] * fused->D[1];
    }
}

/* --- the matrix exponential (scipy.linalg.expm) -------------------------------------------- */
#define EXPM_NN (EXPM_MAX_N * EXPM_MAX_N)

/* out = x @ y, n x n row-major (out distinct from x and y) */
static void matmul(const double *x, const double *y, int n, double *out)
{
    for (int i = 0; i < n; i++)
        for (int j = 0; j < n; j++) {
            double s = 0.0;
            for (int k = 0; k < n; k++) s += x[i * n + k] * y[k * n + j];
            out[i * n + j] = s;
        }
}

/* the 1-norm: the largest column sum of |a| */
static double norm1(const double *a, int n)
{
    double best = 0.0;
    for (int j = 0; j < n; j++) {
        double s = 0.0;
        for (int i = 0; i < n; i++) s += fabs(a[i * n + j]);
        if (s > best) best = s;
    }
    return best;
}

/* out = |A|^T v: one "spin" of the power estimates of pick_pade_structure */
static void abs_spin(const double *abs_a, const double *v, int n, double *out)
{
    for (int j = 0; j < n; j++) {
        double s = 0.0;
        for (int i = 0; i < n; i++) s += abs_a[i * n + j] * v[i];
        out[j] = s;
    }
}

static double max_entry(const double *v, int n)
{
    double best = 0.0;
    for (int i = 0; i < n; i++)
        if (v[i] > best) best = v[i];
    return best;
}

/* ceil(log2(x) / d) clipped at 0 (0 also where x is 0 or not a number, where C's cast is undefined) */
static int ell(double x, double d)
{
    double l = ceil(log2(x) / d);
    return (l > 0 && l < 1e9) ? (int)l : 0;
}

/* pick_pade_structure: the Pade degree m and the scaling s for a = pw[0] (Al-Mohy and Higham
 * 2009, with exact 1-norms of the powers and |A|-powers for the truncation-error correction
 * ell). Fills pw[1] = A^2, pw[2] = A^4, pw[3] = A^6, pw[4] = A^8 (m = 9) or A^10 (m = 13), and
 * with s > 0 scales A, A^2, A^4, A^6 by 2^-s, 4^-s, 16^-s, 64^-s. */
static void pick_pade_structure(double pw[5][EXPM_NN], int n, int *m, int *s)
{
    static const double theta[5] = {1.495585217958292e-002, 2.539398330063230e-001, 9.504178996162932e-001,
                                    2.097847961257068e+000, 4.250000000000000e+000};
    static const double coeff[5] = {1.1191048088221578e-11, 1.1167770708198077e-06, 4.9826124310493469e-01,
                                    6.5662862500000000e+05, 1.2573361865339437e+19};
    double abs_a[EXPM_NN], work[2][EXPM_MAX_N], norm_a, d4, d6, d8, d10, eta0, eta2, eta3, eta4;
    int i, k, n2 = n * n;

    *s = 0;
    for (i = 0; i < n2; i++) abs_a[i] = fabs(pw[0][i]);
    for (i = 0; i < n; i++) work[0][i] = 1.0;
    abs_spin(abs_a, work[0], n, work[1]);
    norm_a = max_entry(work[1], n);

    matmul(pw[0], pw[0], n, pw[1]);
    matmul(pw[1], pw[1], n, pw[2]);
    matmul(pw[1], pw[2], n, pw[3]);
    d4 = pow(norm1(pw[2], n), 0.25);
    d6 = pow(norm1(pw[3], n), 1.0 / 6.0);
    eta0 = fmax(d4, d6);

    /* m = 3: |A|^7 */
    for (k = 0; k < 3; k++) {
        abs_spin(abs_a, work[1], n, work[0]);
        abs_spin(abs_a, work[0], n, work[1]);
    }
    if (eta0 < theta[0] && ell(max_entry(work[1], n) / norm_a / coeff[0], 6) == 0) {
        *m = 3;
        return;
    }
    /* m = 5: |A|^11 */
    for (k = 0; k < 2; k++) {
        abs_spin(abs_a, work[1], n, work[0]);
        abs_spin(abs_a, work[0], n, work[1]);
    }
    if (eta0 < theta[1] && ell(max_entry(work[1], n) / norm_a / coeff[1], 10) == 0) {
        *m = 5;
        return;
    }
    /* m = 7: |A|^15 */
    matmul(pw[2], pw[2], n, pw[4]);
    d8 = pow(norm1(pw[4], n), 0.125);
    eta2 = fmax(d6, d8);
    for (k = 0; k < 2; k++) {
        abs_spin(abs_a, work[1], n, work[0]);
        abs_spin(abs_a, work[0], n, work[1]);
    }
    if (eta2 < theta[2] && ell(max_entry(work[1], n) / norm_a / coeff[2], 14) == 0) {
        *m = 7;
        return;
    }
    /* m = 9: |A|^19 */
    for (k = 0; k < 2; k++) {
        abs_spin(abs_a, work[1], n, work[0]);
        abs_spin(abs_a, work[0], n, work[1]);
    }
    if (eta2 < theta[3] && ell(max_entry(work[1], n) / norm_a / coeff[3], 18) == 0) {
        *m = 9;
        return;
    }
    /* m = 13, scaled and squared */
    matmul(pw[2], pw[3], n, pw[4]);
    d10 = pow(norm1(pw[4], n), 0.1);
    eta3 = fmax(d8, d10);
    eta4 = fmin(eta2, eta3);
    *s = ell(eta4 / theta[4], 1.0);
    if (*s != 0) {
        double two_pow_s = pow(2.0, -(*s));
        for (i = 0; i < n2; i++) abs_a[i] *= two_pow_s;
        two_pow_s = pow(2.0, -19.0 * (*s)); /* work has spun 19 times already */
        for (i = 0; i < n; i++) work[1][i] *= two_pow_s;
        norm_a *= pow(2.0, -(*s));
    }
    /* |A|^27 of the scaled A */
    for (k = 0; k < 4; k++) {
        abs_spin(abs_a, work[1], n, work[0]);
        abs_spin(abs_a, work[0], n, work[1]);
    }
    *s += ell(max_entry(work[1], n) / norm_a / coeff[4], 26.0);
    *m = 13;
    if (*s != 0) {
        double s0 = pow(2.0, -*s), s1 = pow(4.0, -*s), s2 = pow(16.0, -*s), s3 = pow(64.0, -*s);
        for (i = 0; i < n2; i++) {
            pw[0][i] *= s0;
            pw[1][i] *= s1;
            pw[2][i] *= s2;
            pw[3][i] *= s3;
        }
    }
}

/* Solve q x = b for x (n x n, row-major; b is overwritten by x): LU with partial pivoting. */
static void lu_solve(double *q, double *b, int n)
{
    for (int k = 0; k < n; k++) {
        int p = k;
        for (int i = k + 1; i < n; i++)
            if (fabs(q[i * n + k]) > fabs(q[p * n + k])) p = i;
        if (p != k)
            for (int j = 0; j < n; j++) {
                double t = q[k * n + j];
                q[k * n + j] = q[p * n + j];
                q[p * n + j] = t;
                t = b[k * n + j];
                b[k * n + j] = b[p * n + j];
                b[p * n + j] = t;
            }
        for (int i = k + 1; i < n; i++) {
            double l = q[i * n + k] / q[k * n + k];
            if (l == 0.0) continue;
            for (int j = k + 1; j < n; j++) q[i * n + j] -= l * q[k * n + j];
            for (int j = 0; j < n; j++) b[i * n + j] -= l * b[k * n + j];
        }
    }
    for (int k = n - 1; k >= 0; k--)
        for (int j = 0; j < n; j++) {
            double t = b[k * n + j];
            for (int i = k + 1; i < n; i++) t -= q[k * n + i] * b[i * n + j];
            b[k * n + j] = t / q[k * n + k];
        }
}

/* pade_UV_calc: r = (V - U)^-1 (V + U) = I + 2 (V - U)^-1 U of degree m from the powers pw
 * (pick_pade_structure); pw is used as scratch. */
static void pade_uv_calc(double pw[5][EXPM_NN], int n, int m, double *r)
{
    double u[EXPM_NN], v[EXPM_NN], t[EXPM_NN], w[EXPM_NN];
    int i, j, n2 = n * n;
    const double *a = pw[0], *a2 = pw[1], *a4 = pw[2], *a6 = pw[3], *a8 = pw[4];

    if (m == 3) {
        static const double b[3] = {120.0, 60.0, 12.0};
        matmul(a, a2, n, u);
        for (i = 0; i < n2; i++) {
            u[i] += b[1] * a[i];
            v[i] = b[2] * a2[i];
        }
        for (i = 0; i < n; i++) v[i * n + i] += b[0];
    } else if (m == 5) {
        static const double b[5] = {30240.0, 15120.0, 3360.0, 420.0, 30.0};
        for (i = 0; i < n2; i++) {
            t[i] = a4[i] + b[3] * a2[i];
            v[i] = b[4] * a4[i] + b[2] * a2[i];
        }
        for (i = 0; i < n; i++) {
            t[i * n + i] += b[1];
            v[i * n + i] += b[0];
        }
        matmul(a, t, n, u);
    } else if (m == 7) {
        static const double b[7] = {17297280.0, 8648640.0, 1995840.0, 277200.0, 25200.0, 1512.0, 56.0};
        for (i = 0; i < n2; i++) {
            t[i] = a6[i] + b[5] * a4[i] + b[3] * a2[i];
            v[i] = b[6] * a6[i] + b[4] * a4[i] + b[2] * a2[i];
        }
        for (i = 0; i < n; i++) {
            t[i * n + i] += b[1];
            v[i * n + i] += b[0];
        }
        matmul(a, t, n, u);
    } else if (m == 9) {
        static const double b[9] = {17643225600.0, 8821612800.0, 2075673600.0, 302702400.0, 30270240.0,
                                    2162160.0,     110880.0,     3960.0,       90.0};
        for (i = 0; i < n2; i++) {
            t[i] = a8[i] + b[7] * a6[i] + b[5] * a4[i] + b[3] * a2[i];
            v[i] = b[8] * a8[i] + b[6] * a6[i] + b[4] * a4[i] + b[2] * a2[i];
        }
        for (i = 0; i < n; i++) {
            t[i * n + i] += b[1];
            v[i * n + i] += b[0];
        }
        matmul(a, t, n, u);
    } else { /* m == 13 */
        static const double b[13] = {64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
                                     1187353796428800.0,  129060195264000.0,   10559470521600.0,
                                     670442572800.0,      33522128640.0,       1323241920.0,
                                     40840800.0,          960960.0,            16380.0,
                                     182.0};
        double q[EXPM_NN], nn[EXPM_NN], rr[EXPM_NN];
        /* U = A (A6 (A6 + b11 A4 + b9 A2) + b7 A6 + b5 A4 + b3 A2 + b1 I),
         * V = A6 (b12 A6 + b10 A4 + b8 A2) + b6 A6 + b4 A4 + b2 A2 + b0 I */
        for (i = 0; i < n2; i++) {
            nn[i] = b[7] * a6[i] + b[5] * a4[i] + b[3] * a2[i];
            q[i] = b[12] * a6[i] + b[10] * a4[i] + b[8] * a2[i];
            rr[i] = b[6] * a6[i] + b[4] * a4[i] + b[2] * a2[i];
            w[i] = a6[i] + b[11] * a4[i] + b[9] * a2[i];
        }
        for (i = 0; i < n; i++) {
            nn[i * n + i] += b[1];
            rr[i * n + i] += b[0];
        }
        matmul(a6, q, n, v);
        for (i = 0; i < n2; i++) v[i] += rr[i];
        matmul(a6, w, n, t);
        for (i = 0; i < n2; i++) t[i] += nn[i];
        matmul(a, t, n, u);
    }
    for (i = 0; i < n2; i++) {
        v[i] -= u[i];
        r[i] = u[i];
    }
    lu_solve(v, r, n);
    for (i = 0; i < n2; i++) r[i] *= 2.0;
    for (j = 0; j < n; j++) r[j * n + j] += 1.0;
}

/* _exp_sinch: (exp(x[k+1]) - exp(x[k])) / (x[k+1] - x[k]), exp(x[k]) where the two are equal (Higham 10.42) */
static void exp_sinch(const double *x, int n, double *out)
{
    for (int k = 0; k + 1 < n; k++) {
        double dx = x[k + 1] - x[k];
        out[k] = dx == 0.0 ? exp(x[k]) : (exp(x[k + 1]) - exp(x[k])) / dx;
    }
}

void expm(const double *a, int n, double *e)
{
    double pw[5][EXPM_NN], sq[EXPM_NN], diag[EXPM_MAX_N], sd[EXPM_MAX_N], scaled[EXPM_MAX_N], sinch[EXPM_MAX_N];
    int lower = 0, upper = 0, m, s, i, j, k;

    for (i = 0; i < n; i++) /* scipy.linalg.bandwidth */
        for (j = 0; j < n; j++)
            if (a[i * n + j] != 0.0) {
                if (i - j > lower) lower = i - j;
                if (j - i > upper) upper = j - i;
            }
    if (lower == 0 && upper == 0) {
        for (i = 0; i < n * n; i++) e[i] = 0.0;
        for (i = 0; i < n; i++) e[i * n + i] = exp(a[i * n + i]);
        return;
    }
    memcpy(pw[0], a, sizeof(double) * (size_t)(n * n));
    pick_pade_structure(pw, n, &m, &s);
    pade_uv_calc(pw, n, m, e);
    if (s != 0) {
        if (upper == 0 || lower == 0) {
            /* triangular: squaring with the diagonal and the first off-diagonal recomputed exactly */
            int low = upper == 0; /* lower triangular: the subdiagonal */
            for (i = 0; i < n; i++) diag[i] = a[i * n + i];
            for (k = 0; k + 1 < n; k++) sd[k] = low ? a[(k + 1) * n + k] : a[k * n + k + 1];
            for (i = 0; i < n; i++) e[i * n + i] = exp(diag[i] * pow(2.0, -s));
            for (int level = s - 1; level >= 0; level--) {
                double f = pow(2.0, -level);
                matmul(e, e, n, sq);
                memcpy(e, sq, sizeof(double) * (size_t)(n * n));
                for (i = 0; i < n; i++) {
                    scaled[i] = diag[i] * f;
                    e[i * n + i] = exp(scaled[i]);
                }
                exp_sinch(scaled, n, sinch);
                for (k = 0; k + 1 < n; k++) {
                    double v = sinch[k] * (sd[k] * f);
                    if (low)
                        e[(k + 1) * n + k] = v;
                    else
                        e[k * n + k + 1] = v;
                }
            }
        } else {
            for (k = 0; k < s; k++) {
                matmul(e, e, n, sq);
                memcpy(e, sq, sizeof(double) * (size_t)(n * n));
            }
        }
    }
    if (lower == 0) /* np.triu / np.tril of the triangular result */
        for (i = 0; i < n; i++)
            for (j = 0; j < i; j++) e[i * n + j] = 0.0;
    else if (upper == 0)
        for (i = 0; i < n; i++)
            for (j = i + 1; j < n; j++) e[i * n + j] = 0.0;
}

/* Exact step matrices over h [s] from one matrix exponential of the augmented system: the state
 * (x, y, ydot) with y' = ydot, ydot' = 0, which exp(M h) maps over h. */
void discretise(const StateSpace *ss, double h, Discretised *disc)
{
    double big[EXPM_NN], e[EXPM_NN];
    int n = ss->n, m = N_MEASUREMENTS, nb = n + 2 * m, i, j;

    for (i = 0; i < nb * nb; i++) big[i] = 0.0;
    for (i = 0; i < n; i++) {
        for (j = 0; j < n; j++) big[i * nb + j] = ss->A[i][j] * h;
        for (j = 0; j < m; j++) big[i * nb + n + j] = ss->B[i][j] * h;
    }
    for (i = 0; i < m; i++) big[(n + i) * nb + n + m + i] = h;
    expm(big, nb, e);
    for (i = 0; i < n; i++) {
        for (j = 0; j < n; j++) disc->Phi[i][j] = e[i * nb + j];
        for (j = 0; j < m; j++) {
            disc->Gamma0[i][j] = e[i * nb + n + j];
            disc->Gamma1[i][j] = e[i * nb + n + m + j];
        }
    }
}

/* New states after one step of disc with measurements y + ydot tau: x Phi^T + y Gamma0^T + ydot Gamma1^T */
void advance(ChannelStates x, Measurements y, Measurements ydot, const Discretised *disc, int n,
             ChannelStates x_new)
{
    for (int c = 0; c < N_CHANNELS; c++)
        for (int i = 0; i < n; i++) {
            double px = 0.0;
            for (int j = 0; j < n; j++) px += x[c][j] * disc->Phi[i][j];
            x_new[c][i] = px + (y[c][0] * disc->Gamma0[i][0] + y[c][1] * disc->Gamma0[i][1]) +
                          (ydot[c][0] * disc->Gamma1[i][0] + ydot[c][1] * disc->Gamma1[i][1]);
        }
}

/* --- ChannelController: the layer's model_* functions ------------------------------------------ */
typedef struct {
    double h;
    Discretised disc;
} StepMatrices;

typedef struct {
    const ChannelModel *model;
    int n; /* states per channel */
    double *par[CHANNEL_MAX_PARAMS];
    double *acc, *gap, *acc_rate, *gap_rate; /* inputs (Instance.real) */
    double *out_voltage, *out_voltage_rate;  /* outputs (Instance.real) */
    int signal_acc, signal_gap;
    /* derived from the parameters */
    int have_ss;
    StateSpace ss;
    Fused fused;
    StepMatrices steps[CACHE_SIZE]; /* least recently used first */
    int n_steps;
    /* state */
    ChannelStates x;
    /* cached until an input, step, state or parameter change */
    int have_measured, have_voltage, have_rate;
    double acc_now[N_CHANNELS], gap_now[N_CHANNELS];
    double v[N_CHANNELS], v_rate[N_CHANNELS];
} ChannelController;

static void drop_outputs(ChannelController *cc)
{
    cc->have_measured = cc->have_voltage = cc->have_rate = 0;
}

static void parameter_values(const ChannelController *cc, double *values)
{
    for (int i = 0; i < cc->model->n_params; i++) values[i] = *cc->par[i];
}

static void log_bad_parameter(void *ctx, const char *text)
{
    fmu_bad_parameter((const Instance *)ctx, "%s", text);
}

/* state_space: the matrices from the FMU parameters; 0 (after logging why) if they are impossible */
static int state_space(Instance *inst, ChannelController *cc)
{
    double values[CHANNEL_MAX_PARAMS];
    if (cc->have_ss) return 1;
    parameter_values(cc, values);
    if (cc->model->check_params(values, log_bad_parameter, inst) > 0) return 0;
    memset(&cc->ss, 0, sizeof cc->ss);
    cc->model->matrices(values, &cc->ss);
    cc->ss.n = cc->n;
    fuse_channel(&cc->ss, &cc->fused);
    cc->have_ss = 1;
    return 1;
}

/* _step_matrices: exact step matrices for h [s], computed once per step size (state_space() first) */
static const Discretised *step_matrices(ChannelController *cc, double h)
{
    StepMatrices hit;
    int i;
    for (i = 0; i < cc->n_steps; i++)
        if (cc->steps[i].h == h) break;
    if (i < cc->n_steps) {
        hit = cc->steps[i];
    } else {
        hit.h = h;
        discretise(&cc->ss, h, &hit.disc);
        if (cc->n_steps == CACHE_SIZE) i = 0; /* drop the least recently used */
        else i = cc->n_steps++;
    }
    memmove(&cc->steps[i], &cc->steps[i + 1], sizeof(StepMatrices) * (size_t)(cc->n_steps - 1 - i));
    cc->steps[cc->n_steps - 1] = hit;
    return &cc->steps[cc->n_steps - 1].disc;
}

/* _measured_now: acc and gap at the current time (cached with the outputs) */
static void measured_now(Instance *inst, ChannelController *cc)
{
    if (cc->have_measured) return;
    fmu_effective_input(inst, cc->signal_acc, cc->acc_now);
    fmu_effective_input(inst, cc->signal_gap, cc->gap_now);
    cc->have_measured = 1;
}

/* _measured: (y, ydot), the measurements at the current time and their rates */
static void measured(Instance *inst, ChannelController *cc, Measurements y, Measurements ydot)
{
    measured_now(inst, cc);
    measurements(cc->acc_now, cc->gap_now, y);
    measurements(cc->acc_rate, cc->gap_rate, ydot);
}

/* _voltage_rate: the secant over the step ahead (as doStep will take it if nothing changes), or the
 * derivative C (A x + B y) + D ydot (parameter rate_outputs) */
static void voltage_rate(Instance *inst, ChannelController *cc)
{
    if (fmu_secant_rates(inst) == 1) {
        Measurements y, ydot, y_ahead;
        ChannelStates x_ahead;
        double h = inst->step_hint, v_ahead[N_CHANNELS];
        measured(inst, cc, y, ydot);
        advance(cc->x, y,
                ydot, step_matrices(cc, h), cc->n, x_ahead);
        for (int c = 0; c < N_CHANNELS; c++) {
            y_ahead[c][0] = y[c][0] + ydot[c][0] * h;
            y_ahead[c][1] = y[c][1] + ydot[c][1] * h;
        }
        voltage(x_ahead, y_ahead, &cc->ss,
                v_ahead);
        for (int c = 0; c < N_CHANNELS; c++) cc->v_rate[c] = (v_ahead[c] - cc->v[c]) / h;
    } else {
        double v[N_CHANNELS];
        measured_now(inst, cc);
        voltage_and_derivative(cc->x, cc->acc_now, cc->gap_now, cc->acc_rate,
                               cc->gap_rate, &cc->fused, cc->n, v, cc->v_rate);
    }
}

void *model_create(Instance *inst)
{
    const ChannelModel *model = channel_model();
    ChannelController *cc;
    int i;

    if (model->n_states > CHANNEL_MAX_STATES || model->n_params > CHANNEL_MAX_PARAMS) {
        fmu_log_error(inst, "%s: %d states and %d parameters per channel, at most %d and %d", model->description,
                      model->n_states, model->n_params, CHANNEL_MAX_STATES, CHANNEL_MAX_PARAMS);
        return NULL;
    }
    cc = (ChannelController *)calloc(1, sizeof *cc);
    if (!cc) {
        fmu_log_error(inst, "out of memory");
        return NULL;
    }
    cc->model = model;
    cc->n = model->n_states;
    for (i = 0; i < model->n_params; i++)
        if (!(cc->par[i] = fmu_real(inst, model->param_names[i], 0))) goto fail;
    cc->acc = fmu_real(inst, "acc", N_CHANNELS);
    cc->gap = fmu_real(inst, "gap", N_CHANNELS);
    cc->acc_rate = fmu_real(inst, "acc_rate", N_CHANNELS);
    cc->gap_rate = fmu_real(inst, "gap_rate", N_CHANNELS);
    cc->out_voltage = fmu_real(inst, "voltage", N_CHANNELS);
    cc->out_voltage_rate = fmu_real(inst, "voltage_rate", N_CHANNELS);
    if (!cc->acc || !cc->gap || !cc->acc_rate || !cc->gap_rate || !cc->out_voltage || !cc->out_voltage_rate) goto fail;
    cc->signal_acc = fmu_add_signal(inst, "acc", "acc_rate", NULL, N_CHANNELS);
    cc->signal_gap = fmu_add_signal(inst, "gap", "gap_rate", NULL, N_CHANNELS);
    if (cc->signal_acc < 0 || cc->signal_gap < 0) goto fail;
    if (fmu_mark_rate_outputs(inst, "voltage_rate", N_CHANNELS) < 0) goto fail;
    return cc;
fail:
    free(cc);
    return NULL;
}

void model_free(Instance *inst, void *model)
{
    (void)inst;
    free(model);
}

void model_parameters_changed(Instance *inst, void *model)
{
    ChannelController *cc = (ChannelController *)model;
    (void)inst;
    cc->have_ss = 0;
    cc->n_steps = 0; /* step matrices depend on the parameters */
    drop_outputs(cc);
}

int model_parameter_problems(Instance *inst, void *model)
{
    ChannelController *cc = (ChannelController *)model;
    double values[CHANNEL_MAX_PARAMS];
    parameter_values(cc, values);
    return cc->model->check_params(values, log_bad_parameter, inst);
}

void model_inputs_changed(Instance *inst, void *model, int signal)
{
    (void)inst;
    (void)signal; /* every output of a channel reaches both of its inputs */
    drop_outputs((ChannelController *)model);
}

fmi2Status model_update_outputs(Instance *inst, void *model, int with_rates)
{
    ChannelController *cc = (ChannelController *)model;
    if (!state_space(inst, cc)) return fmi2Error;
    if (!cc->have_voltage) {
        Measurements y;
        measured_now(inst, cc);
        measurements(cc->acc_now, cc->gap_now, y);
        voltage(cc->x, y, &cc->ss, cc->v);
        cc->have_voltage = 1;
    }
    memcpy(cc->out_voltage, cc->v, sizeof cc->v);
    if (with_rates) {
        if (!cc->have_rate) {
            voltage_rate(inst, cc);
            cc->have_rate = 1;
        }
        memcpy(cc->out_voltage_rate, cc->v_rate, sizeof cc->v_rate);
    }
    return fmi2OK;
}

fmi2Status model_do_step(Instance *inst, void *model, double t, double h)
{
    ChannelController *cc = (ChannelController *)model;
    Measurements y, ydot;
    ChannelStates x;
    if (!state_space(inst, cc)) return fmi2Error;
    measured(inst, cc, y, ydot);
    advance(cc->x, y,
            ydot, step_matrices(cc, h), cc->n, x);
    for (int c = 0; c < N_CHANNELS; c++)
        for (int i = 0; i < cc->n; i++)
            if (!isfinite(x[c][i])) {
                fmu_log_error(inst, "t = %.6f s: controller state became non-finite", t + h);
                return fmi2Discard; /* as pythonfmu returns a step its do_step rejected */
            }
    memcpy(cc->x, x, sizeof x);
    inst->t = t + h;
    inst->step_hint = h;
    drop_outputs(cc);
    return fmi2OK;
}

size_t model_state_size(Instance *inst, void *model)
{
    (void)inst;
    return (size_t)(N_CHANNELS * ((ChannelController *)model)->n);
}

void model_state_save(Instance *inst, void *model, double *out)
{
    ChannelController *cc = (ChannelController *)model;
    (void)inst;
    for (int c = 0; c < N_CHANNELS; c++)
        for (int i = 0; i < cc->n; i++) *out++ = cc->x[c][i];
}

fmi2Status model_state_restore(Instance *inst, void *model, const double *in, size_t n)
{
    ChannelController *cc = (ChannelController *)model;
    if (n != (size_t)(N_CHANNELS * cc->n)) {
        fmu_log_error(inst, "FMU state: %u controller states, expected %d", (unsigned)n, N_CHANNELS * cc->n);
        return fmi2Error;
    }
    for (int c = 0; c < N_CHANNELS; c++)
        for (int i = 0; i < cc->n; i++) cc->x[c][i] = *in++;
    drop_outputs(cc);
    return fmi2OK;
}
