/* FMI 2.0 co-simulation model of the guideway girders: the C twin of
 * fmus/guideway/maglev_guideway_fmu.py (class MaglevGuideway, build_setup, guideway_outputs).
 *
 * A thin shell over maglev_guideway_model.c, behind the model_* functions of the shared layer
 * (fmus/native/maglev_fmu_support.h). The guideway knows where the 16 loads and 8 sensors are
 * from its parameters (constant speed, car-centre start and the points' offsets from the car
 * centre), so no output depends directly on an input. The rate outputs wdot_* and wdot_*_step2
 * are, with rate_outputs = "secant", the secants of the surface over the next two steps, the
 * girders integrated on with the load line of the last step; with "derivative" the rate now.
 *
 * The Python FMU's GeometryCache (the time-only geometry of a block of upcoming steps, computed
 * at once with numpy, looked up within 1e-12 s of a block time) is only a speed-up. Here a
 * geometry is computed when first used and kept in a few slots keyed by its times: the
 * lookahead's first step is the next doStep, its second the next lookahead's first, and their
 * end points are the next outputs'. A slot matches a time within TIME_TOL_S, as the Python's
 * cache does: a master's k h and the FMU's t + h differ in the last bit, and an exact match
 * missed a third of the lookups. A kept geometry differs from a new computation at the asked
 * time by that rounding of the points' positions only (V * 1e-12 s at most), so no result
 * depends on which calls came before beyond roundings.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "maglev_fmu_support.h"
#include "maglev_guideway_model.h"

#define N_LOADS 16 /* magnets of the vehicle */
#define N_POINTS 8 /* gap sensors of the vehicle */
#define N_SURFACE (N_LOADS + N_POINTS)
#define KIMM02_FILE "profiles/kimm02_synthetic.csv" /* the shipped synthetic KIMM stand-in, in resources/ */
#define GEOMETRY_SLOTS 3 /* the geometries of now, one step and two steps ahead */
#define TIME_TOL_S 1e-12 /* [s] a kept geometry's time this close is the time asked (GeometryCache's TIME_TOL_S) */

/* Everything derived from the parameters once per initialisation (GuidewaySetup). */
typedef struct {
    GuidewayParams params;
    Irregularity irregularity;
    double speed_m_s, x_car0_m, max_substep_s;
    double magnet_rel_m[N_LOADS], sensor_rel_m[N_POINTS];
    double ahead_m; /* output points this close before a support are beyond it */
} GuidewaySetup;

/* A kept step_geometry: of the step of h [s] in n sub-steps from t [s] (start time t0). */
typedef struct {
    int valid, n;
    double t, t0, h;
    StepGeometry g;
} StepSlot;

/* A kept point_geometry: of the 24 points (magnets, then sensors) at time t [s] (start time t0). */
typedef struct {
    int valid;
    double t, t0;
    PointGeometry g;
} PointSlot;

typedef struct {
    /* parameters (in Instance.real / integer / boolean / string) */
    double *span_length, *mass_per_length, *first_frequency, *damping_ratio, *profile_scale, *fade_in_length;
    double *speed, *x_car0, *x_magnet_rel, *x_sensor_rel, *max_substep;
    int *n_spans, *n_modes, *deflection_ratio, *monitor_span, *rigid;
    fmi2ValueReference profile;
    /* inputs */
    double *force, *force_rate;
    int force_signal;
    /* outputs */
    double *w_magnet, *wdot_magnet, *wdot_magnet_step2, *w_sensor, *wdot_sensor, *wdot_sensor_step2;
    double *x_magnet, *x_sensor, *deflection_mid, *moment_mid;
    /* derived data: valid while have_setup */
    int have_setup;
    GuidewaySetup setup;
    GuidewayWork work;
    StepSlot steps[GEOMETRY_SLOTS];
    PointSlot points[GEOMETRY_SLOTS];
    int next_step, next_point; /* the slot a new geometry takes (the oldest) */
    Problems problems;
    /* the modal state, (q_rows, q_cols) = the Python's (n_spans, modes_active); one block holds
     * q, qd, the next step's (swapped in when it succeeds) and the lookahead's */
    int q_rows, q_cols;
    double *block, *q, *qd, *q_next, *qd_next, *q_ahead, *qd_ahead;
    /* the load line of the last step (force at its start, rate): the lookahead continues it */
    double last_force[N_LOADS], last_rate[N_LOADS];
    double load_time; /* the start of the last step [s] */
    /* cached outputs: at time out_t (start time out_t0); the rates also for the step hint out_h */
    int out_valid, rates_valid;
    double out_t, out_t0, out_h;
    double w_now[N_SURFACE], wdot_now[N_SURFACE]; /* the surface and its derivative at out_t */
} Model;

static double car_position(const GuidewaySetup *s, double elapsed_s) { return s->x_car0_m + s->speed_m_s * elapsed_s; }

static void drop_outputs(Model *m) { m->out_valid = m->rates_valid = 0; }

/* --- the setup ------------------------------------------------------------------------------- */
static void release_setup(Model *m) {
    if (!m->have_setup) return;
    guideway_params_release(&m->setup.params);
    irregularity_release(&m->setup.irregularity);
    guideway_work_release(&m->work);
    for (int i = 0; i < GEOMETRY_SLOTS; i++) m->steps[i].valid = m->points[i].valid = 0; /* the buffers stay */
    m->have_setup = 0;
    drop_outputs(m); /* they came from this setup (model_update_outputs trusts valid outputs) */
}

/* build_params: GuidewayParams from the FMI parameters; -1 after adding the problems. */
static int build_params(const Model *m, GuidewayParams *p, Problems *problems) {
    memset(p, 0, sizeof *p);
    p->span_length_m = *m->span_length;
    p->n_spans = *m->n_spans;
    p->n_modes = *m->n_modes;
    p->damping_ratio = *m->damping_ratio;
    p->rigid = *m->rigid != 0;
    p->monitor_span = *m->monitor_span - 1; /* FMI numbering is 1-based */
    const int ratio = *m->deflection_ratio;
    if (ratio) {
        char err[PROBLEM_CHARS];
        if (from_deflection_ratio(ratio, &p->mass_per_length_kg_m, &p->first_frequency_hz, err, sizeof err)) {
            add_problem(problems, "%s", err);
            return -1;
        }
    } else {
        p->mass_per_length_kg_m = *m->mass_per_length;
        p->first_frequency_hz = *m->first_frequency;
    }
    const int before = problems->n;
    check_params(p, problems);
    return problems->n > before ? -1 : 0;
}

static const struct {
    const char *name;
    double scale;
} NAMED_PROFILES[] = {{"KIMM01", 0.5}, {"KIMM02", 1.0}, {"KIMM03", 1.5}, {"NONE", 0.0}};

/* build_irregularity: the irregularity named by `profile` (KIMM01/02/03/none) or read from a
 * CSV file; -1 after adding the problem. */
static int build_irregularity(const Instance *inst, const Model *m, Irregularity *irr, Problems *problems) {
    const char *text = fmu_string_value(inst, m->profile);
    char name[1024], upper[1024], lower[1024], shown[2100], value[40];
    while (*text == ' ' || (*text >= '\t' && *text <= '\r')) text++;
    size_t n = strlen(text);
    while (n && (text[n - 1] == ' ' || (text[n - 1] >= '\t' && text[n - 1] <= '\r'))) n--;
    if (n >= sizeof name) n = sizeof name - 1;
    memcpy(name, text, n);
    name[n] = '\0';
    for (size_t i = 0; i <= n; i++) {
        upper[i] = (char)(name[i] >= 'a' && name[i] <= 'z' ? name[i] - 'a' + 'A' : name[i]);
        lower[i] = (char)(name[i] >= 'A' && name[i] <= 'Z' ? name[i] - 'A' + 'a' : name[i]);
    }
    const double scale = *m->profile_scale, fade = *m->fade_in_length;
    if (!(isfinite(scale) && scale >= 0)) {
        fmu_repr_float(scale, value, sizeof value);
        add_problem(problems, "profile_scale = %s must be a finite number >= 0", value);
        return -1;
    }
    if (!(isfinite(fade) && fade >= 0)) {
        fmu_repr_float(fade, value, sizeof value);
        add_problem(problems, "fade_in_length = %s must be a finite number >= 0 m", value);
        return -1;
    }
    char err[PROBLEM_CHARS];
    if (strcmp(upper, "NONE") == 0) {
        if (irregularity_none(irr) == 0) return 0;
        add_problem(problems, "out of memory for the irregularity");
        return -1;
    }
    double *x = NULL, *z = NULL, factor = 1.0;
    int samples = 0, status;
    int named = -1;
    for (int i = 0; i < 3; i++)
        if (strcmp(upper, NAMED_PROFILES[i].name) == 0) named = i;
    if (named >= 0) {
        char path[4096];
        if (!fmu_resource_path(inst, KIMM02_FILE, path, sizeof path)) {
            add_problem(problems, "profile file '%s' does not exist (the FMU has no resources folder)", KIMM02_FILE);
            return -1;
        }
        status = read_profile_csv(path, &x, &z, &samples, err, sizeof err);
        factor = NAMED_PROFILES[named].scale * scale;
    } else {
        n = strlen(lower);
        if (!(n >= 4 && strcmp(lower + n - 4, ".csv") == 0)) {
            fmu_repr_str(name, shown, sizeof shown);
            add_problem(problems, "profile = %s must be one of ['KIMM01', 'KIMM02', 'KIMM03', 'NONE'] or a .csv file", shown);
            return -1;
        }
        status = read_profile_csv(name, &x, &z, &samples, err, sizeof err);
        factor = scale;
    }
    if (status == 0) status = irregularity_init(irr, x, z, samples, factor, fade, 0.0, err, sizeof err);
    free(x);
    free(z);
    if (status) add_problem(problems, "%s", err);
    return status;
}

/* build_setup: check every parameter and derive the setup; -1 with all problems listed. */
static int build_setup(const Instance *inst, const Model *m, GuidewaySetup *s, Problems *problems) {
    char value[40];
    memset(s, 0, sizeof *s);
    problems->n = 0;
    build_params(m, &s->params, problems); /* only fields: nothing to release */
    const int irregularity_ok = build_irregularity(inst, m, &s->irregularity, problems) == 0;
    const double speed = *m->speed, max_substep = *m->max_substep;
    if (!(isfinite(speed) && speed >= 0.0)) {
        fmu_repr_float(speed, value, sizeof value);
        add_problem(problems, "speed = %s must be a finite number >= 0", value);
    }
    if (!(isfinite(max_substep) && max_substep > 0)) {
        fmu_repr_float(max_substep, value, sizeof value);
        add_problem(problems, "max_substep = %s must be a finite number > 0", value);
    }
    int finite = isfinite(*m->x_car0) != 0;
    for (int i = 0; i < N_LOADS; i++) finite &= isfinite(m->x_magnet_rel[i]) != 0;
    for (int i = 0; i < N_POINTS; i++) finite &= isfinite(m->x_sensor_rel[i]) != 0;
    if (!finite) add_problem(problems, "x_car0, x_magnet_rel and x_sensor_rel must be finite");
    if (problems->n) {
        if (irregularity_ok) irregularity_release(&s->irregularity);
        return -1;
    }
    s->speed_m_s = speed;
    s->x_car0_m = *m->x_car0;
    s->max_substep_s = max_substep;
    memcpy(s->magnet_rel_m, m->x_magnet_rel, sizeof s->magnet_rel_m);
    memcpy(s->sensor_rel_m, m->x_sensor_rel, sizeof s->sensor_rel_m);
    s->ahead_m = s->speed_m_s * SUPPORT_AHEAD_S;
    return 0;
}

/* The modal state in the shape (rows, cols), zero (the state keeps its values if it has that
 * shape already and `keep`). 0, or -1 (memory). */
static int shape_state(Model *m, int rows, int cols, int keep) {
    if (keep && rows == m->q_rows && cols == m->q_cols && m->block) return 0;
    const size_t n = (size_t)rows * (size_t)cols;
    double *block = calloc(6 * (n ? n : 1), sizeof(double));
    if (!block) return -1;
    free(m->block);
    m->block = block;
    m->q = block;
    m->qd = block + n;
    m->q_next = block + 2 * n;
    m->qd_next = block + 3 * n;
    m->q_ahead = block + 4 * n;
    m->qd_ahead = block + 5 * n;
    m->q_rows = rows;
    m->q_cols = cols;
    return 0;
}

/* setup(): the derived data, built if missing (the state zeroed if its shape is not the
 * parameters' one). 0, or -1 with m->problems listing why. */
static int setup(Instance *inst, Model *m) {
    if (!m->have_setup) {
        if (build_setup(inst, m, &m->setup, &m->problems)) return -1;
        if (guideway_params_derive(&m->setup.params) || guideway_work_init(&m->work, &m->setup.params, N_LOADS)) {
            guideway_params_release(&m->setup.params);
            irregularity_release(&m->setup.irregularity);
            guideway_work_release(&m->work);
            m->problems.n = 0;
            add_problem(&m->problems, "out of memory for %d spans of %d modes", m->setup.params.n_spans,
                        m->setup.params.n_modes);
            return -1;
        }
        m->have_setup = 1;
    }
    const GuidewayParams *p = &m->setup.params;
    if (shape_state(m, p->n_spans, p->modes_active, 1)) {
        release_setup(m);
        m->problems.n = 0;
        add_problem(&m->problems, "out of memory for the girder state");
        return -1;
    }
    return 0;
}

/* The reason setup() failed, as the Python FMU gives it: one line per problem. */
static void log_problems(const Instance *inst, const Model *m) {
    for (int i = 0; i < m->problems.n; i++) {
        /* _parameter_problems splits the joined message at "; " */
        const char *text = m->problems.text[i];
        for (;;) {
            const char *cut = strstr(text, "; ");
            if (!cut) {
                fmu_bad_parameter(inst, "%s", text);
                break;
            }
            fmu_bad_parameter(inst, "%.*s", (int)(cut - text), text);
            text = cut + 2;
        }
    }
}

static int count_problems(const Model *m) {
    int n = 0;
    for (int i = 0; i < m->problems.n; i++)
        for (const char *c = m->problems.text[i]; c; c = strstr(c, "; ") ? strstr(c, "; ") + 2 : NULL) n++;
    return n;
}

/* --- model evaluation ---------------------------------------------------------------------------- */
/* The geometry of the step of h [s] from t [s] (the loads at car_position(t - t0) + x_magnet_rel):
 * kept, or computed into the oldest slot; NULL if out of memory. */
static const StepGeometry *step_geometry_at(const Instance *inst, Model *m, double t, double h) {
    const GuidewaySetup *s = &m->setup;
    const int n = fmu_substeps(h, s->max_substep_s);
    for (int i = 0; i < GEOMETRY_SLOTS; i++) {
        const StepSlot *slot = &m->steps[i];
        if (slot->valid && fabs(slot->t - t) <= TIME_TOL_S && slot->t0 == inst->t0 && slot->h == h && slot->n == n)
            return &slot->g;
    }
    StepSlot *slot = &m->steps[m->next_step];
    m->next_step = (m->next_step + 1) % GEOMETRY_SLOTS;
    const double x_car = car_position(s, t - inst->t0);
    double x0[N_LOADS];
    for (int k = 0; k < N_LOADS; k++) x0[k] = x_car + s->magnet_rel_m[k];
    slot->valid = step_geometry(x0, N_LOADS, s->speed_m_s, h, &s->params, n, &slot->g) == 0;
    if (!slot->valid) return NULL;
    slot->t = t;
    slot->t0 = inst->t0;
    slot->h = h;
    slot->n = n;
    return &slot->g;
}

/* The geometry of the 24 output points (magnets, then sensors) at time t [s], kept or computed;
 * NULL if out of memory. */
static const PointGeometry *point_geometry_at(const Instance *inst, Model *m, double t) {
    const GuidewaySetup *s = &m->setup;
    for (int i = 0; i < GEOMETRY_SLOTS; i++) {
        const PointSlot *slot = &m->points[i];
        if (slot->valid && fabs(slot->t - t) <= TIME_TOL_S && slot->t0 == inst->t0) return &slot->g;
    }
    PointSlot *slot = &m->points[m->next_point];
    m->next_point = (m->next_point + 1) % GEOMETRY_SLOTS;
    const double x_car = car_position(s, t - inst->t0);
    double x[N_SURFACE];
    for (int k = 0; k < N_LOADS; k++) x[k] = x_car + s->magnet_rel_m[k];
    for (int k = 0; k < N_POINTS; k++) x[N_LOADS + k] = x_car + s->sensor_rel_m[k];
    slot->valid = point_geometry(x, N_SURFACE, &s->params, &s->irregularity, s->ahead_m, &slot->g) == 0;
    if (!slot->valid) return NULL;
    slot->t = t;
    slot->t0 = inst->t0;
    return &slot->g;
}

/* _advance: the modal state (q, qd) after a step of h [s] from t with loads force + force_rate*tau;
 * -1 if out of memory. */
static int step_state(const Instance *inst, Model *m, double *q, double *qd, double t, double h, const double *force,
                      const double *force_rate) {
    if (!m->setup.params.modes_active) return 0; /* advance() of a rigid guideway: nothing moves */
    const StepGeometry *g = step_geometry_at(inst, m, t, h);
    if (!g) return -1;
    advance(q, qd, g, force, force_rate, &m->setup.params, &m->work);
    return 0;
}

/* guideway_outputs: the surface under the 24 points at time t [s] from the modal state (w, wdot
 * may be NULL); -1 if out of memory. */
static int surface_at(const Instance *inst, Model *m, const double *q, const double *qd, double t, double *w,
                      double *wdot) {
    const PointGeometry *g = point_geometry_at(inst, m, t);
    if (!g) return -1;
    active_surface(g, q, qd, m->setup.speed_m_s, w, wdot, NULL);
    return 0;
}

/* The outputs at the current time but the rates (_outputs without the lookahead); -1 if out of memory. */
static int base_outputs(Instance *inst, Model *m) {
    const GuidewaySetup *s = &m->setup;
    if (surface_at(inst, m, m->q, m->qd, inst->t, m->w_now, m->wdot_now)) return -1;
    const double x_car = car_position(s, inst->t - inst->t0);
    memcpy(m->w_magnet, m->w_now, N_LOADS * sizeof(double));
    memcpy(m->w_sensor, m->w_now + N_LOADS, N_POINTS * sizeof(double));
    for (int k = 0; k < N_LOADS; k++) m->x_magnet[k] = x_car + s->magnet_rel_m[k];
    for (int k = 0; k < N_POINTS; k++) m->x_sensor[k] = x_car + s->sensor_rel_m[k];
    const GuidewayParams *p = &s->params;
    const double *q_span = m->q + (size_t)p->monitor_span * (size_t)p->modes_active;
    midspan_values(q_span, p, m->deflection_mid, m->moment_mid); /* = midspan_deflection, midspan_moment */
    m->out_valid = 1;
    m->out_t = inst->t;
    m->out_t0 = inst->t0;
    return 0;
}

/* wdot_*, wdot_*_step2: the secants of the surface over the next two steps (the step hint h),
 * the girders integrated on with the load line of the last step, so that they depend on no
 * input (a point that crosses a support within a step sees the slope change there); with
 * rate_outputs = "derivative" the rate now, also as the preview. -1 if out of memory. */
static int rate_outputs(Instance *inst, Model *m) {
    const double t = inst->t, h = inst->step_hint;
    double *wdot[2][2] = {{m->wdot_magnet, m->wdot_sensor}, {m->wdot_magnet_step2, m->wdot_sensor_step2}};
    if (fmu_secant_rates(inst) != 1) {
        for (int k = 0; k < 2; k++) {
            memcpy(wdot[k][0], m->wdot_now, N_LOADS * sizeof(double));
            memcpy(wdot[k][1], m->wdot_now + N_LOADS, N_POINTS * sizeof(double));
        }
    } else {
        const size_t n = (size_t)m->q_rows * (size_t)m->q_cols;
        double w[N_SURFACE], ahead[N_SURFACE], force[N_LOADS];
        memcpy(w, m->w_now, sizeof w);
        memcpy(m->q_ahead, m->q, n * sizeof(double));
        memcpy(m->qd_ahead, m->qd, n * sizeof(double));
        for (int k = 0; k < 2; k++) {
            const double start = t + k * h;
            for (int i = 0; i < N_LOADS; i++) force[i] = m->last_force[i] + m->last_rate[i] * (start - m->load_time);
            if (step_state(inst, m, m->q_ahead, m->qd_ahead, start, h, force, m->last_rate) ||
                surface_at(inst, m, m->q_ahead, m->qd_ahead, start + h, ahead, NULL))
                return -1;
            for (int i = 0; i < N_SURFACE; i++) {
                const double secant = (ahead[i] - w[i]) / h;
                if (i < N_LOADS) wdot[k][0][i] = secant;
                else wdot[k][1][i - N_LOADS] = secant;
                w[i] = ahead[i];
            }
        }
    }
    m->rates_valid = 1;
    m->out_h = h;
    return 0;
}

/* --- the model_* functions of the layer ------------------------------------------------------------ */
void *model_create(Instance *inst) {
    Model *m = calloc(1, sizeof *m);
    if (!m) {
        fmu_log_error(inst, "%s: out of memory", inst->name);
        return NULL;
    }
    m->span_length = fmu_real(inst, "span_length", 0);
    m->n_spans = fmu_integer(inst, "n_spans");
    m->n_modes = fmu_integer(inst, "n_modes");
    m->mass_per_length = fmu_real(inst, "mass_per_length", 0);
    m->first_frequency = fmu_real(inst, "first_frequency", 0);
    m->deflection_ratio = fmu_integer(inst, "deflection_ratio");
    m->damping_ratio = fmu_real(inst, "damping_ratio", 0);
    m->rigid = fmu_boolean(inst, "rigid");
    m->monitor_span = fmu_integer(inst, "monitor_span");
    m->profile = fmu_string_ref(inst, "profile");
    m->profile_scale = fmu_real(inst, "profile_scale", 0);
    m->fade_in_length = fmu_real(inst, "fade_in_length", 0);
    m->speed = fmu_real(inst, "speed", 0);
    m->x_car0 = fmu_real(inst, "x_car0", 0);
    m->x_magnet_rel = fmu_real(inst, "x_magnet_rel", N_LOADS);
    m->x_sensor_rel = fmu_real(inst, "x_sensor_rel", N_POINTS);
    m->max_substep = fmu_real(inst, "max_substep", 0);
    m->force = fmu_real(inst, "force", N_LOADS);
    m->force_rate = fmu_real(inst, "force_rate", N_LOADS);
    m->w_magnet = fmu_real(inst, "w_magnet", N_LOADS);
    m->wdot_magnet = fmu_real(inst, "wdot_magnet", N_LOADS);
    m->wdot_magnet_step2 = fmu_real(inst, "wdot_magnet_step2", N_LOADS);
    m->w_sensor = fmu_real(inst, "w_sensor", N_POINTS);
    m->wdot_sensor = fmu_real(inst, "wdot_sensor", N_POINTS);
    m->wdot_sensor_step2 = fmu_real(inst, "wdot_sensor_step2", N_POINTS);
    m->x_magnet = fmu_real(inst, "x_magnet", N_LOADS);
    m->x_sensor = fmu_real(inst, "x_sensor", N_POINTS);
    m->deflection_mid = fmu_real(inst, "deflection_mid", 0);
    m->moment_mid = fmu_real(inst, "moment_mid", 0);
    const void *found[] = {m->span_length, m->n_spans, m->n_modes, m->mass_per_length, m->first_frequency,
                           m->deflection_ratio, m->damping_ratio, m->rigid, m->monitor_span, m->profile_scale,
                           m->fade_in_length, m->speed, m->x_car0, m->x_magnet_rel, m->x_sensor_rel, m->max_substep,
                           m->force, m->force_rate, m->w_magnet, m->wdot_magnet, m->wdot_magnet_step2, m->w_sensor,
                           m->wdot_sensor, m->wdot_sensor_step2, m->x_magnet, m->x_sensor, m->deflection_mid,
                           m->moment_mid};
    int ok = m->profile != (fmi2ValueReference)-1;
    for (size_t i = 0; i < sizeof found / sizeof found[0]; i++) ok &= found[i] != NULL;
    if (ok) {
        m->force_signal = fmu_add_signal(inst, "force", "force_rate", NULL, N_LOADS);
        fmu_require_rate(inst, m->force_signal, "force", "force_rate"); /* RATE_REQUIRED of the Python */
        ok = m->force_signal >= 0 && fmu_mark_rate_outputs(inst, "wdot_magnet", N_LOADS) == 0 &&
             fmu_mark_rate_outputs(inst, "wdot_magnet_step2", N_LOADS) == 0 &&
             fmu_mark_rate_outputs(inst, "wdot_sensor", N_POINTS) == 0 &&
             fmu_mark_rate_outputs(inst, "wdot_sensor_step2", N_POINTS) == 0;
    }
    if (!ok || shape_state(m, 0, 0, 0)) { /* the Python's q = zeros((0, 0)) until the setup */
        free(m->block);
        free(m);
        return NULL;
    }
    return m;
}

void model_free(Instance *inst, void *model) {
    (void)inst;
    Model *m = model;
    if (!m) return;
    release_setup(m);
    for (int i = 0; i < GEOMETRY_SLOTS; i++) {
        step_geometry_release(&m->steps[i].g);
        point_geometry_release(&m->points[i].g);
    }
    free(m->block);
    free(m);
}

void model_parameters_changed(Instance *inst, void *model) {
    (void)inst;
    Model *m = model;
    release_setup(m); /* derived data must be rebuilt; the state keeps its values if its shape stays */
    drop_outputs(m);
}

int model_parameter_problems(Instance *inst, void *model) {
    Model *m = model;
    if (setup(inst, m) == 0) return 0;
    log_problems(inst, m);
    return count_problems(m);
}

void model_inputs_changed(Instance *inst, void *model, int signal) {
    (void)inst;
    /* no output depends on an input (the lookahead uses the load line of the last step); the
     * Python drops its outputs at exitInitializationMode, which comes here with -1 */
    if (signal < 0) drop_outputs(model);
}

fmi2Status model_update_outputs(Instance *inst, void *model, int with_rates) {
    Model *m = model;
    /* outputs still valid (a master reads one value per call): nothing to check or compute;
     * out_valid implies a setup, as every change of parameters or state drops the outputs */
    const int have_outputs = m->out_valid && m->out_t == inst->t && m->out_t0 == inst->t0;
    if (have_outputs && (!with_rates || (m->rates_valid && m->out_h == inst->step_hint))) return fmi2OK;
    if (setup(inst, m)) {
        log_problems(inst, m);
        return fmi2Error;
    }
    if (!(m->out_valid && m->out_t == inst->t && m->out_t0 == inst->t0)) {
        m->rates_valid = 0;
        if (base_outputs(inst, m)) goto memory;
    }
    if (with_rates && !(m->rates_valid && m->out_h == inst->step_hint) && rate_outputs(inst, m)) goto memory;
    return fmi2OK;
memory:
    drop_outputs(m);
    fmu_log_error(inst, "%s: out of memory for the guideway's geometry", inst->name);
    return fmi2Error;
}

fmi2Status model_do_step(Instance *inst, void *model, double t, double h) {
    Model *m = model;
    fmu_check_wiring(inst, t, h);
    if (setup(inst, m)) {
        log_problems(inst, m);
        return fmi2Error;
    }
    double force[N_LOADS];
    fmu_effective_input(inst, m->force_signal, force);
    const size_t n = (size_t)m->q_rows * (size_t)m->q_cols;
    memcpy(m->q_next, m->q, n * sizeof(double));
    memcpy(m->qd_next, m->qd, n * sizeof(double));
    if (step_state(inst, m, m->q_next, m->qd_next, t, h, force, m->force_rate)) {
        fmu_log_error(inst, "%s: out of memory for the guideway's geometry", inst->name);
        return fmi2Error;
    }
    int finite = 1;
    for (size_t i = 0; i < n; i++) finite &= isfinite(m->q_next[i]) && isfinite(m->qd_next[i]);
    if (!finite) {
        fmu_log(inst, fmi2Error, "t = %.6f s: girder state became non-finite; step rejected", t + h);
        return fmi2Discard;
    }
    double *swap = m->q;
    m->q = m->q_next;
    m->q_next = swap;
    swap = m->qd;
    m->qd = m->qd_next;
    m->qd_next = swap;
    inst->t = t + h;
    drop_outputs(m);
    /* copies: the inputs are set in place, and the lookahead must not see new ones */
    memcpy(m->last_force, force, sizeof m->last_force);
    memcpy(m->last_rate, m->force_rate, sizeof m->last_rate);
    m->load_time = t;
    inst->step_hint = h;
    return fmi2OK;
}

/* The state: (q_rows, q_cols), q, qd, the load line of the last step (force, rate), its start. */
size_t model_state_size(Instance *inst, void *model) {
    (void)inst;
    const Model *m = model;
    return 2 + 2 * (size_t)m->q_rows * (size_t)m->q_cols + 2 * N_LOADS + 1;
}

void model_state_save(Instance *inst, void *model, double *out) {
    (void)inst;
    const Model *m = model;
    const size_t n = (size_t)m->q_rows * (size_t)m->q_cols;
    out[0] = m->q_rows;
    out[1] = m->q_cols;
    memcpy(out + 2, m->q, n * sizeof(double));
    memcpy(out + 2 + n, m->qd, n * sizeof(double));
    memcpy(out + 2 + 2 * n, m->last_force, sizeof m->last_force);
    memcpy(out + 2 + 2 * n + N_LOADS, m->last_rate, sizeof m->last_rate);
    out[2 + 2 * n + 2 * N_LOADS] = m->load_time;
}

fmi2Status model_state_restore(Instance *inst, void *model, const double *in, size_t n_in) {
    Model *m = model;
    if (n_in < 2 + 2 * N_LOADS + 1 || !(in[0] >= 0 && in[1] >= 0 && in[0] <= 1e6 && in[1] <= 1e6) ||
        in[0] != floor(in[0]) || in[1] != floor(in[1])) {
        fmu_log_error(inst, "%s: the girder state of the snapshot is not one of this FMU", inst->name);
        return fmi2Error;
    }
    const int rows = (int)in[0], cols = (int)in[1];
    const size_t n = (size_t)rows * (size_t)cols;
    if (n_in != 2 + 2 * n + 2 * N_LOADS + 1) {
        fmu_log_error(inst, "%s: the girder state of the snapshot is not one of this FMU", inst->name);
        return fmi2Error;
    }
    /* the setup stays unless the snapshot brought other parameters (the layer dropped it then)
     * or another state shape (rebuilt, and the shape checked, on first use) */
    if (m->have_setup && (rows != m->setup.params.n_spans || cols != m->setup.params.modes_active)) release_setup(m);
    if (shape_state(m, rows, cols, 1)) {
        fmu_log_error(inst, "%s: out of memory", inst->name);
        return fmi2Error;
    }
    memcpy(m->q, in + 2, n * sizeof(double));
    memcpy(m->qd, in + 2 + n, n * sizeof(double));
    memcpy(m->last_force, in + 2 + 2 * n, sizeof m->last_force);
    memcpy(m->last_rate, in + 2 + 2 * n + N_LOADS, sizeof m->last_rate);
    m->load_time = in[2 + 2 * n + 2 * N_LOADS];
    drop_outputs(m);
    return fmi2OK;
}
