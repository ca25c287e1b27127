/* Equations of the 10-DOF EMS maglev vehicle: the C twin of fmus/vehicle/maglev_vehicle_model.py.
 *
 * The functions carry the names of the Python functions they mirror (prefixed vehicle_) and do
 * the same operations in the same order: the magnet law, the circuit equation and the RK4
 * stages as the Python writes them out, the matrix products as FastVehicle's kernels take them
 * through numpy and numba, that is through OpenBLAS (below, "the sums of the matrix
 * products"). So on a machine whose OpenBLAS uses the Haswell/Zen kernels this C gives the
 * Python FMU's numbers bit for bit; elsewhere it agrees with them to rounding.
 */
#include "maglev_vehicle_model.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "maglev_fmu_support.h" /* fmu_repr_float, fmu_repr_str */

/* --- derived electromagnetic constants (docs/equations.md) --------------------------------------- */
/* F_m0 = (m_c + 4 m_b) g / 16: each magnet carries 1/16 of the weight [N] */
double vehicle_static_magnet_force_n(const VehicleParams *p)
{
    return (p->car_mass_kg + N_BOGIES * p->bogie_mass_kg) * GRAVITY / N_MAGNETS;
}

/* k_i = 2 F_m0 / i0 [N/A] */
double vehicle_current_stiffness_n_a(const VehicleParams *p)
{
    return 2.0 * vehicle_static_magnet_force_n(p) / p->nominal_current_a;
}

/* k_z = 2 F_m0 / z0 [N/m] */
double vehicle_gap_stiffness_n_m(const VehicleParams *p)
{
    return 2.0 * vehicle_static_magnet_force_n(p) / p->nominal_gap_m;
}

/* L0 = mu0 N^2 A / (2 z0) [H] (Eq. 7) */
double vehicle_inductance_h(const VehicleParams *p)
{
    return MU0 * (p->coil_turns * p->coil_turns) * p->pole_area_m2 / (2.0 * p->nominal_gap_m);
}

/* --- parameters ------------------------------------------------------------------------------------ */
static void append_problem(char *out, size_t size, size_t *used, int *count, const char *text)
{
    if (size > 0 && *used < size) {
        int n = snprintf(out + *used, size - *used, "%s%s", *count ? "; " : "", text);
        if (n > 0)
            *used = (size_t)n >= size - *used ? size - 1 : *used + (size_t)n;
    }
    (*count)++;
}

int vehicle_check_params(const VehicleParams *p, char *out, size_t size)
{
    const struct {
        const char *name;
        double value;
        int positive; /* > 0, else >= 0 */
    } checks[] = {
        {"car_mass_kg", p->car_mass_kg, 1},
        {"car_pitch_inertia_kgm2", p->car_pitch_inertia_kgm2, 1},
        {"bogie_mass_kg", p->bogie_mass_kg, 1},
        {"bogie_pitch_inertia_kgm2", p->bogie_pitch_inertia_kgm2, 1},
        {"coil_turns", p->coil_turns, 1},
        {"pole_area_m2", p->pole_area_m2, 1},
        {"nominal_current_a", p->nominal_current_a, 1},
        {"nominal_gap_m", p->nominal_gap_m, 1},
        {"resistance_ohm", p->resistance_ohm, 1},
        {"spring_stiffness_n_m", p->spring_stiffness_n_m, 0},
        {"spring_damping_ns_m", p->spring_damping_ns_m, 0},
    };
    char text[1024], value[40];
    size_t used = 0;
    int count = 0;

    if (size > 0)
        out[0] = '\0';
    for (size_t i = 0; i < sizeof checks / sizeof checks[0]; i++) {
        double x = checks[i].value;
        if (isfinite(x) && (checks[i].positive ? x > 0 : x >= 0))
            continue;
        fmu_repr_float(x, value, sizeof value);
        snprintf(text, sizeof text, "%s = %s must be a finite number %s", checks[i].name, value,
                 checks[i].positive ? "> 0" : ">= 0");
        append_problem(out, size, &used, &count, text);
    }
    if (!p->em_model || (strcmp(p->em_model, "linear") != 0 && strcmp(p->em_model, "nonlinear") != 0)) {
        char quoted[512];
        fmu_repr_str(p->em_model ? p->em_model : "", quoted, sizeof quoted);
        snprintf(text, sizeof text, "em_model = %s must be one of ('linear', 'nonlinear')", quoted);
        append_problem(out, size, &used, &count, text);
    }
    /* the Python also checks the lengths of the offset tuples: here they are arrays of the
     * right size by construction */
    return count;
}

void vehicle_build_matrices(const VehicleParams *p, VehicleMatrices *m)
{
    const double *a = p->bogie_offsets_m, *b = p->spring_offsets_m;
    const double *e = p->magnet_offsets_m, *s = p->sensor_offsets_m;

    memset(m, 0, sizeof *m);
    m->mass[0] = p->car_mass_kg;
    m->mass[1] = p->car_pitch_inertia_kgm2;
    for (int j = 0; j < N_BOGIES; j++) {
        m->mass[2 + j] = p->bogie_mass_kg;
        m->mass[6 + j] = p->bogie_pitch_inertia_kgm2;
    }
    /* z_cbji = z_c - (a_j + b_i) theta_c - z_bj + b_i theta_bj   (Eq. 14) */
    for (int j = 0; j < N_BOGIES; j++)
        for (int i = 0; i < 2; i++) {
            double *row = m->spring[2 * j + i];
            row[0] = 1.0;
            row[1] = -(a[j] + b[i]);
            row[2 + j] = -1.0;
            row[6 + j] = b[i];
        }
    /* bogie_points: a point at offset d on bogie j moves by z_bj - d theta_bj */
    for (int j = 0; j < N_BOGIES; j++) {
        for (int k = 0; k < 4; k++) {
            m->magnet[4 * j + k][2 + j] = 1.0;
            m->magnet[4 * j + k][6 + j] = -e[k];
            m->magnet_x_m[4 * j + k] = a[j] + e[k];
            m->magnet_circuit[4 * j + k] = (4 * j + k) / 2;
        }
        for (int k = 0; k < 2; k++) {
            m->sensor[2 * j + k][2 + j] = 1.0;
            m->sensor[2 * j + k][6 + j] = -s[k];
            m->sensor_x_m[2 * j + k] = a[j] + s[k];
        }
    }
    /* (k_s S^T) S and (c_s S^T) S: `k_s * spring.T @ spring` groups it so, and numpy's matmul
     * (OpenBLAS dgemm) sums each entry as a chain of fused multiply-adds over the springs */
    for (int r = 0; r < N_DOF; r++)
        for (int c = 0; c < N_DOF; c++) {
            double k = 0.0, d = 0.0;
            for (int i = 0; i < N_SPRINGS; i++) {
                k = fma(p->spring_stiffness_n_m * m->spring[i][r], m->spring[i][c], k);
                d = fma(p->spring_damping_ns_m * m->spring[i][r], m->spring[i][c], d);
            }
            m->stiffness[r][c] = k;
            m->damping[r][c] = d;
        }
}

/* --- the sums of the matrix products, as the Python FMU's BLAS takes them ---------------------------
 * The vehicle driven by recorded inputs (the voltages of a closed loop replayed open loop) is
 * unstable: a difference of one rounding grows tenfold every ~80 ms and reaches 1e-9 of peak in
 * ~0.6 s. So to give the Python FMU's outputs for the same inputs over a whole run, the C must
 * round as the Python does, not merely as well. The Python's matrix products go through
 * OpenBLAS: dgemv_t (numba's and numpy's `A @ x` for a C-ordered A) and dgemm (numpy's products
 * of matrices, once). For Haswell and Zen, dgemv_t (kernel/x86_64/dgemv_t_4.c with
 * dgemv_t_microk_haswell-4.c) sums the rows four at a time in four lanes of fused multiply-adds
 * (lane l: columns l, l + 4, ... in order), added as (l0 + l2) + (l1 + l3); two rows left over
 * in two lanes (even, odd columns) of plain multiplies and adds; one row left over in four such
 * lanes; the last cols % 4 columns apart, as y += a0 x0 + a1 x1. dgemm sums each entry as one
 * chain of fused multiply-adds. With another BLAS (or CPU kernel) the Python's own results move
 * by roundings, and these sums agree with them to rounding only. */
/* The lane sums into lane[]: the first term of each lane into the zeroed lane, where
 * fma(a, x, +0) is a x + 0, then rank by rank the lanes' further terms, fused or plain. */
#define GEMV_LANES(NAME, ATTRIBUTE, FMA)                                                   \
    ATTRIBUTE static void NAME(const Gemv *g, const double *x, double *lane)               \
    {                                                                                      \
        for (int f = 0; f < 2; f++) {                                                      \
            double *out = lane + g->lane0[f];                                              \
            const double *a = g->a + g->start[f][0];                                       \
            const unsigned char *c = g->col + g->start[f][0];                              \
            for (int i = 0; i < g->count[f][0]; i++)                                       \
                out[i] = a[i] * x[c[i]] + 0.0;                                             \
            for (int k = 1; k < GEMV_MAX_RANK && g->count[f][k]; k++) {                    \
                a = g->a + g->start[f][k];                                                 \
                c = g->col + g->start[f][k];                                               \
                if (f)                                                                     \
                    for (int i = 0; i < g->count[f][k]; i++)                               \
                        out[i] = FMA(a[i], x[c[i]], out[i]);                               \
                else                                                                       \
                    for (int i = 0; i < g->count[f][k]; i++)                               \
                        out[i] = out[i] + a[i] * x[c[i]];                                  \
            }                                                                              \
        }                                                                                  \
    }
GEMV_LANES(gemv_lanes, , fma)
/* fma() is a call into libm (the binaries are for any x86-64, so the compiler may not emit the
 * instruction), ~90 per evaluation of the vehicle, half its time. Where GCC or clang build
 * for x86-64, a copy compiled for the FMA instruction (the same correctly rounded operation,
 * inline) serves the CPUs that have it. */
#if (defined(__GNUC__) || defined(__clang__)) && defined(__x86_64__) && !defined(__FMA__)
#define HAVE_FMA_COPY 1
GEMV_LANES(gemv_lanes_fma, __attribute__((target("fma"))), __builtin_fma)
#endif

static int cpu_has_fma(void)
{
#ifdef HAVE_FMA_COPY
    __builtin_cpu_init();
    return __builtin_cpu_supports("fma") != 0;
#else
    return 0;
#endif
}

/* the plan of y = A x for the rows x cols matrix A (row stride `stride`) */
static void gemv_plan(Gemv *g, int rows, int cols, const double *A, int stride)
{
    const int nb = cols - cols % 4; /* the columns of the kernels; the rest is the tail */
    int n_lanes = 0, n_terms = 0;
    struct {
        int fused, len, row, lane, step;
    } lanes[GEMV_MAX_LANES];

    memset(g, 0, sizeof *g);
    g->rows = rows;
    g->cols = cols;
    g->hw_fma = cpu_has_fma();
    for (int r = 0; r < rows; r++) {
        const double *row = A + (size_t)r * (size_t)stride;
        /* rows by fours: dgemv_kernel_4x4 (fused); two left over: 4x2 (plain, 2 lanes); one: 4x1 */
        const int fused = r < (rows & ~3);
        const int two = !fused && r < (rows & ~1) && (rows & 2);
        const int n_lane = two ? 2 : 4;
        g->two_lanes[r] = (unsigned char)two;
        for (int l = 0; l < 4; l++) {
            int len = 0;
            g->lane[r][l] = GEMV_MAX_LANES;
            for (int c = l; l < n_lane && c < nb; c += n_lane)
                len += row[c] != 0.0; /* a zero adds nothing (the values are finite) */
            if (len) {
                lanes[n_lanes].fused = fused;
                lanes[n_lanes].len = len;
                lanes[n_lanes].row = r;
                lanes[n_lanes].lane = l;
                lanes[n_lanes++].step = n_lane;
            }
        }
        for (int c = nb; c < cols; c++)
            g->tail[r][c - nb] = row[c];
    }
    /* the lanes of each kind by length, longest first: then rank k is a prefix of them */
    for (int f = 1, next = 0; f >= 0; f--) {
        int n = 0, order[GEMV_MAX_LANES];
        g->lane0[f] = next;
        for (int len = GEMV_MAX_RANK; len >= 1; len--)
            for (int i = 0; i < n_lanes; i++)
                if (lanes[i].fused == f && lanes[i].len == len) {
                    g->lane[lanes[i].row][lanes[i].lane] = (short)(next + n);
                    order[n++] = i;
                }
        for (int k = 0; k < GEMV_MAX_RANK; k++) {
            g->start[f][k] = n_terms;
            for (int j = 0; j < n && lanes[order[j]].len > k; j++) {
                const int i = order[j], step = lanes[i].step;
                const double *row = A + (size_t)lanes[i].row * (size_t)stride;
                int seen = 0;
                for (int c = lanes[i].lane; c < nb; c += step)
                    if (row[c] != 0.0 && seen++ == k) {
                        g->col[n_terms] = (unsigned char)c;
                        g->a[n_terms++] = row[c];
                    }
                g->count[f][k]++;
            }
        }
        next += n;
    }
}

/* y = A x for the first `rows` rows of the plan (all lanes are summed; the rows pick theirs) */
static void gemv_rows(const Gemv *g, const double *x, double *y, int rows)
{
    const int nb = g->cols - g->cols % 4, tail = g->cols % 4;
    double lane[GEMV_MAX_LANES + 1];
#ifdef HAVE_FMA_COPY
    if (g->hw_fma)
        gemv_lanes_fma(g, x, lane);
    else
#endif
        gemv_lanes(g, x, lane);
    lane[GEMV_MAX_LANES] = 0.0;
    for (int r = 0; r < rows; r++) {
        const short *l = g->lane[r];
        /* the kernels' horizontal sums: (l0 + l2) + (l1 + l3), or l0 + l1; then y (zeroed for
         * beta = 0) plus that */
        double sum = g->two_lanes[r] ? lane[l[0]] + lane[l[1]] : (lane[l[0]] + lane[l[2]]) + (lane[l[1]] + lane[l[3]]);
        y[r] = 0.0 + sum;
        if (tail == 2)
            y[r] += g->tail[r][0] * x[nb] + g->tail[r][1] * x[nb + 1];
        else if (tail == 3)
            y[r] += g->tail[r][0] * x[nb] + g->tail[r][1] * x[nb + 1] + g->tail[r][2] * x[nb + 2];
        else if (tail == 1)
            y[r] += g->tail[r][0] * x[nb];
    }
}

static void gemv(const Gemv *g, const double *x, double *y)
{
    gemv_rows(g, x, y, g->rows);
}

/* C = A B (n x k times k x cols) as numpy's matmul through dgemm: one chain of fused
 * multiply-adds over k per entry */
static void gemm(int n, int k, int cols, const double *A, int a_stride, const double *B, int b_stride, double *C,
                 int c_stride)
{
    for (int i = 0; i < n; i++)
        for (int j = 0; j < cols; j++) {
            double acc = 0.0;
            for (int l = 0; l < k; l++)
                acc = fma(A[i * a_stride + l], B[l * b_stride + j], acc);
            C[i * c_stride + j] = acc;
        }
}

/* FastVehicle.__init__: the matrices combined once, as numpy combines them */
static void fast_vehicle(Vehicle *v)
{
    const VehicleMatrices *m = &v->m;
    VehicleKernel *k = &v->k;
    double inv_m[N_DOF], state[N_DOF][2 * N_DOF], force[N_DOF][N_MAGNETS];

    memset(k->gap_map, 0, sizeof k->gap_map);
    for (int c = 0; c < N_DOF; c++) {
        for (int i = 0; i < N_MAGNETS; i++)
            k->gap_map[i][c] = m->magnet[i][c];
        for (int i = 0; i < N_CIRCUITS; i++) {
            k->gap_map[N_MAGNETS + i][c] = m->sensor[i][c];
            k->gap_map[N_MAGNETS + N_CIRCUITS + i][N_DOF + c] = m->sensor[i][c];
        }
    }
    for (int i = 0; i < N_DOF; i++)
        inv_m[i] = 1.0 / m->mass[i];
    /* state = -[K, C] * inv_m[:, None]; force = G^T * inv_m[:, None] */
    for (int i = 0; i < N_DOF; i++) {
        for (int c = 0; c < N_DOF; c++) {
            state[i][c] = -m->stiffness[i][c] * inv_m[i];
            state[i][N_DOF + c] = -m->damping[i][c] * inv_m[i];
        }
        for (int j = 0; j < N_MAGNETS; j++)
            force[i][j] = m->magnet[j][i] * inv_m[i];
    }
    memcpy(k->acc_state, state, sizeof state);
    memcpy(k->acc_force, force, sizeof force);
    gemm(N_CIRCUITS, N_DOF, 2 * N_DOF, &m->sensor[0][0], N_DOF, &state[0][0], 2 * N_DOF, &k->acc_state[N_DOF][0],
         2 * N_DOF);
    gemm(N_CIRCUITS, N_DOF, N_MAGNETS, &m->sensor[0][0], N_DOF, &force[0][0], N_MAGNETS, &k->acc_force[N_DOF][0],
         N_MAGNETS);
    gemv_plan(&k->gap_plan, N_GAPS, 2 * N_DOF, &k->gap_map[0][0], 2 * N_DOF);
    gemv_plan(&k->state_plan, N_ACC, 2 * N_DOF, &k->acc_state[0][0], 2 * N_DOF);
    gemv_plan(&k->force_plan, N_ACC, N_MAGNETS, &k->acc_force[0][0], N_MAGNETS);
    gemv_plan(&k->magnet_plan, N_MAGNETS, N_DOF, &m->magnet[0][0], N_DOF);
}

void vehicle_init(Vehicle *v, const VehicleParams *p)
{
    v->p = *p;
    v->nonlinear = p->em_model && strcmp(p->em_model, "nonlinear") == 0;
    v->p.em_model = v->nonlinear ? "nonlinear" : "linear";
    v->f0 = vehicle_static_magnet_force_n(p);
    v->ki = vehicle_current_stiffness_n_a(p);
    v->kz = vehicle_gap_stiffness_n_m(p);
    v->L0 = vehicle_inductance_h(p);
    vehicle_build_matrices(p, &v->m);
    fast_vehicle(v);
}

/* --- electromagnet ------------------------------------------------------------------------------------ */
/* Attractive force of each magnet [N], total including F_m0. Nonlinear: F_m0 (1+a)^2/(1+b)^2
 * with a = di/i0, b = dz/z0; linear: F_m0 + k_i di - k_z dz (Eq. 2). */
void vehicle_magnet_force(const Vehicle *v, const double di_circuit[N_CIRCUITS], const double dz_magnet[N_MAGNETS],
                          double force[N_MAGNETS])
{
    const double f0 = v->f0, i0 = v->p.nominal_current_a, z0 = v->p.nominal_gap_m;
    if (v->nonlinear) {
        for (int k = 0; k < N_MAGNETS; k++) {
            double ratio = (1.0 + di_circuit[v->m.magnet_circuit[k]] / i0) / (1.0 + dz_magnet[k] / z0);
            force[k] = f0 * ratio * ratio;
        }
    } else {
        for (int k = 0; k < N_MAGNETS; k++)
            force[k] = f0 + v->ki * di_circuit[v->m.magnet_circuit[k]] - v->kz * dz_magnet[k];
    }
}

/* Time rate of each magnet force [N/s], the chain rule of magnet_force: nonlinear
 * 2 F (a'/(1+a) - b'/(1+b)); linear k_i di' - k_z dz'. dzdot: the total rate of the gap. */
void vehicle_magnet_force_rate(const Vehicle *v, const double di_circuit[N_CIRCUITS],
                               const double didt_circuit[N_CIRCUITS], const double dz_magnet[N_MAGNETS],
                               const double dzdot_magnet[N_MAGNETS], double force_rate[N_MAGNETS])
{
    const double f0 = v->f0, i0 = v->p.nominal_current_a, z0 = v->p.nominal_gap_m;
    for (int k = 0; k < N_MAGNETS; k++) {
        int c = v->m.magnet_circuit[k];
        if (v->nonlinear) {
            double one_a = 1.0 + di_circuit[c] / i0;
            double one_b = 1.0 + dz_magnet[k] / z0;
            double ratio = one_a / one_b; /* = magnet_force (force_rate_kernel's operations) */
            double force = f0 * ratio * ratio;
            force_rate[k] = 2.0 * force * (didt_circuit[c] / (i0 * one_a) - dzdot_magnet[k] / (z0 * one_b));
        } else {
            force_rate[k] = v->ki * didt_circuit[c] - v->kz * dzdot_magnet[k];
        }
    }
}

/* Time derivative of the circuit current deviations [A/s] (Eq. 6 / 8, 11): gap and gap_rate
 * the sensor gap deviation of each circuit [m, m/s] (total rate, with the surface's), dv the
 * voltage deviation [V]. */
void vehicle_current_rate(const Vehicle *v, const double di[N_CIRCUITS], const double gap[N_CIRCUITS],
                          const double gap_rate[N_CIRCUITS], const double dv[N_CIRCUITS], double didt[N_CIRCUITS])
{
    const double i0 = v->p.nominal_current_a, z0 = v->p.nominal_gap_m, L0 = v->L0, R = v->p.resistance_ohm;
    if (v->nonlinear) {
        for (int c = 0; c < N_CIRCUITS; c++) {
            double one_b = 1.0 + gap[c] / z0;
            didt[c] = (i0 / z0) * (1.0 + di[c] / i0) / one_b * gap_rate[c] + one_b * (dv[c] - R * di[c]) / L0;
        }
    } else {
        for (int c = 0; c < N_CIRCUITS; c++)
            didt[c] = (i0 / z0) * gap_rate[c] + (dv[c] - R * di[c]) / L0;
    }
}

/* --- mechanics: response_kernel and the kernels around it -------------------------------------------- */
/* response_kernel, with the sensors' accelerations H qdd or without */
static void response(const Vehicle *v, const double y[STATE_SIZE], const double w_magnet[N_MAGNETS],
                     const double w_sensor[N_CIRCUITS], const double wdot_sensor[N_CIRCUITS], VehicleResponse *r,
                     int with_sensor_acc)
{
    const double *di = y + 2 * N_DOF;
    double gaps[N_GAPS], load[N_MAGNETS], acc[N_ACC], acc_load[N_ACC];
    gemv(&v->k.gap_plan, y, gaps);
    for (int k = 0; k < N_MAGNETS; k++)
        r->magnet_gap[k] = gaps[k] - w_magnet[k];
    vehicle_magnet_force(v, di, r->magnet_gap, r->force);
    for (int k = 0; k < N_MAGNETS; k++)
        load[k] = r->force[k] - v->f0;
    gemv(&v->k.state_plan, y, acc);
    gemv(&v->k.force_plan, load, acc_load);
    for (int i = 0; i < N_DOF; i++)
        r->qdd[i] = acc[i] - acc_load[i];
    for (int c = 0; c < N_CIRCUITS; c++) {
        r->sensor_gap[c] = gaps[N_MAGNETS + c] - w_sensor[c];
        r->sensor_gap_rate[c] = gaps[N_MAGNETS + N_CIRCUITS + c] - wdot_sensor[c];
        if (with_sensor_acc)
            r->sensor_acc[c] = acc[N_DOF + c] - acc_load[N_DOF + c];
    }
}

/* Forces, gaps and accelerations for state y on the surface w (down +) under each magnet and
 * sensor [m]; wdot_sensor the surface rate seen by each moving sensor [m/s]. */
void vehicle_respond(const Vehicle *v, const double y[STATE_SIZE], const double w_magnet[N_MAGNETS],
                     const double w_sensor[N_CIRCUITS], const double wdot_sensor[N_CIRCUITS], VehicleResponse *r)
{
    response(v, y, w_magnet, w_sensor, wdot_sensor, r, 1);
}

void vehicle_magnet_gap(const Vehicle *v, const double y[STATE_SIZE], const double w_magnet[N_MAGNETS],
                        double gap[N_MAGNETS])
{
    double gaps[N_MAGNETS];
    gemv_rows(&v->k.gap_plan, y, gaps, N_MAGNETS);
    for (int k = 0; k < N_MAGNETS; k++)
        gap[k] = gaps[k] - w_magnet[k];
}

void vehicle_magnet_qdot(const Vehicle *v, const double qd[N_DOF], double out[N_MAGNETS])
{
    gemv(&v->k.magnet_plan, qd, out);
}

/* dy/dt of the state, given its response and the circuit voltages dv [V] (derivatives_kernel) */
void vehicle_derivatives(const Vehicle *v, const double y[STATE_SIZE], const VehicleResponse *r,
                         const double dv[N_CIRCUITS], double dydt[STATE_SIZE])
{
    memcpy(dydt, y + N_DOF, N_DOF * sizeof *dydt);
    memcpy(dydt + N_DOF, r->qdd, N_DOF * sizeof *dydt);
    vehicle_current_rate(v, y + 2 * N_DOF, r->sensor_gap, r->sensor_gap_rate, dv, dydt + 2 * N_DOF);
}

/* the same affine map as the accelerations of response_kernel, applied to [qdot, qdd] and the
 * force rates */
void vehicle_acceleration_rate(const Vehicle *v, const double y[STATE_SIZE], const double qdd[N_DOF],
                               const double force_rate[N_MAGNETS], double qddd[N_DOF], double jerk[N_CIRCUITS])
{
    double rates[2 * N_DOF], acc[N_ACC], acc_load[N_ACC];
    memcpy(rates, y + N_DOF, N_DOF * sizeof *rates);
    memcpy(rates + N_DOF, qdd, N_DOF * sizeof *rates);
    gemv(&v->k.state_plan, rates, acc);
    gemv(&v->k.force_plan, force_rate, acc_load);
    for (int i = 0; i < N_DOF; i++)
        qddd[i] = acc[i] - acc_load[i];
    for (int c = 0; c < N_CIRCUITS; c++)
        jerk[c] = acc[N_DOF + c] - acc_load[N_DOF + c];
}

void vehicle_rates_now(const Vehicle *v, const double y[STATE_SIZE], const double qdd[N_DOF],
                       const double magnet_gap_[N_MAGNETS], const double sensor_gap[N_CIRCUITS],
                       const double sensor_gap_rate_state[N_CIRCUITS], const double magnet_gap_rate_state[N_MAGNETS],
                       const double wdot_magnet[N_MAGNETS], const double wdot_sensor[N_CIRCUITS],
                       const double dv[N_CIRCUITS], double gap_rate[N_CIRCUITS], double force_rate[N_MAGNETS],
                       double acc_rate[N_CIRCUITS])
{
    const double *di = y + 2 * N_DOF;
    double didt[N_CIRCUITS], dzdot[N_MAGNETS], qddd[N_DOF];
    for (int c = 0; c < N_CIRCUITS; c++)
        gap_rate[c] = sensor_gap_rate_state[c] - wdot_sensor[c];
    vehicle_current_rate(v, di, sensor_gap, gap_rate, dv, didt);
    for (int k = 0; k < N_MAGNETS; k++)
        dzdot[k] = magnet_gap_rate_state[k] - wdot_magnet[k];
    vehicle_magnet_force_rate(v, di, didt, magnet_gap_, dzdot, force_rate);
    vehicle_acceleration_rate(v, y, qdd, force_rate, qddd, acc_rate);
}

/* rates_kernel: derivatives of respond at stage time tau of the inputs' lines */
static void stage_rates(const Vehicle *v, const double y[STATE_SIZE], const VehicleInputs *u, double tau,
                        double dydt[STATE_SIZE])
{
    double w_magnet[N_MAGNETS], w_sensor[N_CIRCUITS], dv[N_CIRCUITS];
    VehicleResponse r;
    for (int k = 0; k < N_MAGNETS; k++)
        w_magnet[k] = u->w_magnet[k] + u->wdot_magnet[k] * tau;
    for (int c = 0; c < N_CIRCUITS; c++) {
        w_sensor[c] = u->w_sensor[c] + u->wdot_sensor[c] * tau;
        dv[c] = u->voltage[c] + u->voltage_rate[c] * tau;
    }
    response(v, y, w_magnet, w_sensor, u->wdot_sensor, &r, 0);
    vehicle_derivatives(v, y, &r, dv, dydt);
}

/* advance_kernel: n_substeps classical RK4 steps of h = dt / n_substeps, the voltages and the
 * surface following voltage + voltage_rate tau and w + wdot tau (docs/equations.md: a magnet travels
 * ~8 cm per 1 ms step at 300 km/h, so the surface must move inside a step) */
void vehicle_advance(const Vehicle *v, const double y_in[STATE_SIZE], const VehicleInputs *u, double dt, int n_substeps,
                     double y_out[STATE_SIZE])
{
    const double h = dt / n_substeps;
    double y[STATE_SIZE], ys[STATE_SIZE], k1[STATE_SIZE], k2[STATE_SIZE], k3[STATE_SIZE], k4[STATE_SIZE];
    memcpy(y, y_in, sizeof y);
    for (int n = 0; n < n_substeps; n++) {
        double tau = n * h, mid = tau + 0.5 * h, end = tau + h;
        stage_rates(v, y, u, tau, k1);
        for (int i = 0; i < STATE_SIZE; i++)
            ys[i] = y[i] + 0.5 * h * k1[i];
        stage_rates(v, ys, u, mid, k2);
        for (int i = 0; i < STATE_SIZE; i++)
            ys[i] = y[i] + 0.5 * h * k2[i];
        stage_rates(v, ys, u, mid, k3);
        for (int i = 0; i < STATE_SIZE; i++)
            ys[i] = y[i] + h * k3[i];
        stage_rates(v, ys, u, end, k4);
        for (int i = 0; i < STATE_SIZE; i++)
            y[i] = y[i] + (h / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
    }
    memcpy(y_out, y, sizeof y);
}

/* magnets whose total gap z0 + dz is <= 0 (they touch the rail); NaN counts as touching, as
 * the Python's ~(z0 + dz > 0) does */
int vehicle_contact_magnets(const Vehicle *v, const double gap[N_MAGNETS], int *idx)
{
    int n = 0;
    for (int k = 0; k < N_MAGNETS; k++)
        if (!(v->p.nominal_gap_m + gap[k] > 0.0)) {
            if (idx)
                idx[n] = k;
            n++;
        }
    return n;
}
