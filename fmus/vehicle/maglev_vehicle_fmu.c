/* FMI 2.0 co-simulation wrapper of the 10-DOF EMS maglev vehicle: the C twin of
 * fmus/vehicle/maglev_vehicle_fmu.py (class MaglevVehicle and its module functions).
 *
 * A thin shell over maglev_vehicle_model.c: every equation lives there; this file maps the FMI
 * variables (found by name in Instance.real, names 1-based: force[1] is magnet 1, the rearmost)
 * onto the model's arrays and keeps the state between communication points, behind the model_*
 * functions of the shared layer (fmus/native/maglev_fmu_support.c). The variables, units and
 * signs are documented in docs/interface.md.
 *
 * Outputs are cached in two levels, as in the Python: the core (everything but the rate
 * outputs), which only a new state, new w inputs or new parameters invalidate, and the rate
 * outputs on top of it (the lookahead of the next step, the dearest part), which any new input
 * invalidates and which are computed only when a getReal reads one of them.
 */
#include <math.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "maglev_fmu_support.h"
#include "maglev_vehicle_model.h"

#define N_MAG N_MAGNETS
#define N_CIR N_CIRCUITS
#define N_BOG N_BOGIES
#define N_SCALAR_PARAMS 11
#define N_GEOMETRY_PARAMS 4
#define MAX_PROBLEMS 4 /* the VehicleParams problems (one text), speed, x_car0, max_substep */
#define PROBLEM_CHARS 2048

/* FMI parameter name -> VehicleParams field (scalars; the geometry arrays element-wise below) */
static const struct {
    const char *name;
    size_t field;
} SCALAR_PARAMS[N_SCALAR_PARAMS] = {
    {"car_mass", offsetof(VehicleParams, car_mass_kg)},
    {"car_pitch_inertia", offsetof(VehicleParams, car_pitch_inertia_kgm2)},
    {"bogie_mass", offsetof(VehicleParams, bogie_mass_kg)},
    {"bogie_pitch_inertia", offsetof(VehicleParams, bogie_pitch_inertia_kgm2)},
    {"spring_stiffness", offsetof(VehicleParams, spring_stiffness_n_m)},
    {"spring_damping", offsetof(VehicleParams, spring_damping_ns_m)},
    {"coil_turns", offsetof(VehicleParams, coil_turns)},
    {"pole_area", offsetof(VehicleParams, pole_area_m2)},
    {"i0", offsetof(VehicleParams, nominal_current_a)},
    {"z0", offsetof(VehicleParams, nominal_gap_m)},
    {"R", offsetof(VehicleParams, resistance_ohm)},
};
static const struct {
    const char *name;
    size_t field;
    int n;
} GEOMETRY_PARAMS[N_GEOMETRY_PARAMS] = {
    {"bogie_offset", offsetof(VehicleParams, bogie_offsets_m), N_BOGIES},
    {"spring_offset", offsetof(VehicleParams, spring_offsets_m), 2},
    {"magnet_offset", offsetof(VehicleParams, magnet_offsets_m), 4},
    {"sensor_offset", offsetof(VehicleParams, sensor_offsets_m), 2},
};

/* vehicle_core's dict: the outputs that depend on the state and w_magnet, w_sensor only, and
 * the state parts of the rates */
typedef struct {
    double force[N_MAG], x_magnet[N_MAG], airgap[N_MAG];
    double x_sensor[N_CIR], gap[N_CIR], acc[N_CIR], current[N_CIR];
    double bogie_acc[N_BOG], carbody_acc, carbody_pitch_acc, contact_magnet;
    double sensor_rate[N_CIR]; /* _sensor_rate = H qdot */
    double magnet_rate[N_MAG]; /* _magnet_rate = G qdot */
    double qdd[N_DOF];         /* _qdd */
} Core;

/* Lookahead: the next step integrated ahead */
typedef struct {
    double step_s;
    double y[STATE_SIZE]; /* the state at its end */
    Core core;            /* the core outputs there */
} Lookahead;

typedef struct {
    int n;
    char text[MAX_PROBLEMS][PROBLEM_CHARS];
} Problems;

typedef struct {
    /* the variables in Instance.real */
    double *scalar[N_SCALAR_PARAMS];
    double *geometry[N_GEOMETRY_PARAMS];
    fmi2ValueReference em_model;
    double *speed, *x_car0, *max_substep;
    double *voltage, *voltage_rate, *w_magnet, *wdot_magnet, *w_sensor, *wdot_sensor;
    double *force, *force_rate, *x_magnet, *airgap, *x_sensor, *gap, *gap_rate, *acc, *acc_rate, *current;
    double *bogie_acc, *carbody_acc, *carbody_pitch_acc, *contact_magnet;
    int sig_voltage, sig_w_magnet, sig_w_sensor;
    /* the state */
    double y[STATE_SIZE];
    /* params(): derived from the parameters, until one changes */
    int have_params, n_problems;
    char *em_model_text; /* str(em_model).strip().lower() */
    size_t em_model_size;
    Vehicle vehicle;
    /* the caches (_u_now, _core, _ahead, the rates part of _out / _flat) */
    int have_u_now, have_core, have_ahead, have_rates;
    VehicleInputs u_now;
    Core core;
    Lookahead ahead;
} VehicleFmu;

static const double NO_SURFACE_RATE[N_CIR]; /* zeros: respond's sensor_gap_rate is then H qdot exactly */

/* --- parameters ------------------------------------------------------------------------------------ */
/* str(em_model).strip().lower() (ASCII: the values that make sense are ASCII) into the model */
static int strip_lower(VehicleFmu *m, const char *text)
{
    const char *space = " \t\n\v\f\r\x1c\x1d\x1e\x1f";
    size_t n;
    while (*text && strchr(space, *text))
        text++;
    n = strlen(text);
    while (n && strchr(space, text[n - 1]))
        n--;
    if (n + 1 > m->em_model_size) {
        char *grown = realloc(m->em_model_text, n + 1);
        if (!grown)
            return 0;
        m->em_model_text = grown;
        m->em_model_size = n + 1;
    }
    for (size_t i = 0; i < n; i++)
        m->em_model_text[i] = (char)(text[i] >= 'A' && text[i] <= 'Z' ? text[i] - 'A' + 'a' : text[i]);
    m->em_model_text[n] = '\0';
    return 1;
}

/* build_params: VehicleParams from the FMI parameter values */
static void build_params(const VehicleFmu *m, VehicleParams *p)
{
    memset(p, 0, sizeof *p);
    for (int i = 0; i < N_SCALAR_PARAMS; i++)
        *(double *)((char *)p + SCALAR_PARAMS[i].field) = *m->scalar[i];
    for (int g = 0; g < N_GEOMETRY_PARAMS; g++)
        memcpy((char *)p + GEOMETRY_PARAMS[g].field, m->geometry[g], (size_t)GEOMETRY_PARAMS[g].n * sizeof(double));
    p->em_model = m->em_model_text;
}

static void add_problem(Problems *out, const char *fmt, const char *name, double value)
{
    char repr[40];
    fmu_repr_float(value, repr, sizeof repr);
    snprintf(out->text[out->n++], PROBLEM_CHARS, fmt, name, repr);
}

/* parameter_problems: the texts of the Python's, in its order (build_params' ValueError, then
 * speed, x_car0, max_substep) */
static void parameter_problems(const VehicleFmu *m, const VehicleParams *p, Problems *out)
{
    double speed = *m->speed, x_car0 = *m->x_car0, max_substep = *m->max_substep;
    out->n = 0;
    if (vehicle_check_params(p, out->text[0], PROBLEM_CHARS) > 0)
        out->n++;
    if (!(isfinite(speed) && speed >= 0))
        add_problem(out, "%s = %s must be a finite number >= 0 m/s", "speed", speed);
    if (!isfinite(x_car0))
        add_problem(out, "%s = %s must be finite", "x_car0", x_car0);
    if (!(isfinite(max_substep) && max_substep > 0))
        add_problem(out, "%s = %s must be a finite number > 0 s", "max_substep", max_substep);
}

/* params(): the Vehicle of the current parameters, NULL (after saying why) if they are
 * impossible: the Python raises ValueError there, and nothing is evaluated */
static const Vehicle *params(Instance *inst, VehicleFmu *m)
{
    if (!m->have_params) {
        VehicleParams p;
        Problems problems;
        if (!strip_lower(m, fmu_string_value(inst, m->em_model))) {
            fmu_log_error(inst, "%s: out of memory", inst->name);
            return NULL;
        }
        build_params(m, &p);
        parameter_problems(m, &p, &problems);
        m->n_problems = problems.n;
        if (problems.n == 0)
            vehicle_init(&m->vehicle, &p);
        m->have_params = 1;
    }
    if (m->n_problems) {
        fmu_log_error(inst, "%s: the vehicle cannot be evaluated with impossible parameters "
                            "(fmi2ExitInitializationMode says which)", inst->name);
        return NULL;
    }
    return &m->vehicle;
}

static double car_position(const Instance *inst, const VehicleFmu *m, double t)
{
    return *m->x_car0 + *m->speed * (t - inst->t0);
}

/* --- the caches ---------------------------------------------------------------------------------------- */
/* _drop_outputs: forget every cached output (new state, new w inputs, new parameters) */
static void drop_outputs(VehicleFmu *m)
{
    m->have_core = m->have_ahead = m->have_u_now = m->have_rates = 0;
}

/* _inputs_now: the inputs as they stand at the current time; after a doStep and before new
 * inputs are set, the values extrapolated with their rates (_extrapolated_inputs: the value
 * and the slope of each signal set before now; the voltage's rate is kept as set) */
static const VehicleInputs *inputs_now(const Instance *inst, VehicleFmu *m)
{
    if (!m->have_u_now) {
        VehicleInputs *u = &m->u_now;
        memcpy(u->voltage, m->voltage, sizeof u->voltage);
        memcpy(u->voltage_rate, m->voltage_rate, sizeof u->voltage_rate);
        memcpy(u->w_magnet, m->w_magnet, sizeof u->w_magnet);
        memcpy(u->wdot_magnet, m->wdot_magnet, sizeof u->wdot_magnet);
        memcpy(u->w_sensor, m->w_sensor, sizeof u->w_sensor);
        memcpy(u->wdot_sensor, m->wdot_sensor, sizeof u->wdot_sensor);
        if (!fmu_inputs_are_current(inst)) {
            if (!fmu_signal_is_current(inst, m->sig_voltage))
                fmu_effective_input(inst, m->sig_voltage, u->voltage);
            if (!fmu_signal_is_current(inst, m->sig_w_magnet)) {
                fmu_effective_input(inst, m->sig_w_magnet, u->w_magnet);
                fmu_effective_rate(inst, m->sig_w_magnet, u->wdot_magnet);
            }
            if (!fmu_signal_is_current(inst, m->sig_w_sensor)) {
                fmu_effective_input(inst, m->sig_w_sensor, u->w_sensor);
                fmu_effective_rate(inst, m->sig_w_sensor, u->wdot_sensor);
            }
        }
        m->have_u_now = 1;
    }
    return &m->u_now;
}

/* first_contact: 0, or the number of the first magnet on the rail (total gap <= 0) */
static int first_contact(const Vehicle *v, const double magnet_gap[N_MAG])
{
    int idx[N_MAG];
    return vehicle_contact_magnets(v, magnet_gap, idx) ? idx[0] + 1 : 0;
}

/* vehicle_core: the outputs that depend on the state and w_magnet, w_sensor only */
static void vehicle_core(const Vehicle *v, const double y[STATE_SIZE], const VehicleInputs *u, double x_car_m,
                         Core *core)
{
    const VehicleMatrices *mat = &v->m;
    const double *qd = y + N_DOF;
    VehicleResponse r;
    int near_rail = 0;

    vehicle_respond(v, y, u->w_magnet, u->w_sensor, NO_SURFACE_RATE, &r);
    memcpy(core->force, r.force, sizeof core->force);
    memcpy(core->airgap, r.magnet_gap, sizeof core->airgap);
    memcpy(core->gap, r.sensor_gap, sizeof core->gap);
    memcpy(core->acc, r.sensor_acc, sizeof core->acc);
    memcpy(core->current, y + 2 * N_DOF, sizeof core->current);
    memcpy(core->bogie_acc, r.qdd + 2, sizeof core->bogie_acc);
    memcpy(core->sensor_rate, r.sensor_gap_rate, sizeof core->sensor_rate);
    memcpy(core->qdd, r.qdd, sizeof core->qdd);
    core->carbody_acc = r.qdd[0];
    core->carbody_pitch_acc = r.qdd[1];
    vehicle_magnet_qdot(v, qd, core->magnet_rate);
    for (int k = 0; k < N_MAG; k++) {
        core->x_magnet[k] = x_car_m + mat->magnet_x_m[k];
        /* almost always none: the full search only when some gap is near the rail (NaN too) */
        if (!(r.magnet_gap[k] > -0.5 * v->p.nominal_gap_m))
            near_rail = 1;
    }
    for (int c = 0; c < N_CIR; c++)
        core->x_sensor[c] = x_car_m + mat->sensor_x_m[c];
    core->contact_magnet = near_rail ? first_contact(v, r.magnet_gap) : 0.0;
}

/* look_ahead: the step of step_s [s] ahead with the inputs u as lines, as doStep will take it if
 * nothing changes: the state at its end and the core outputs there, on the inputs as they
 * will stand (x_car_end_m: the car centre then) */
static void look_ahead(const Vehicle *v, const double y[STATE_SIZE], const VehicleInputs *u, double x_car_end_m,
                       double step_s, double max_substep, Lookahead *out)
{
    VehicleInputs u1 = *u;
    vehicle_advance(v, y, u, step_s, fmu_substeps(step_s, max_substep), out->y);
    for (int c = 0; c < N_CIR; c++) {
        u1.voltage[c] = u->voltage[c] + u->voltage_rate[c] * step_s;
        u1.w_sensor[c] = u->w_sensor[c] + u->wdot_sensor[c] * step_s;
    }
    for (int k = 0; k < N_MAG; k++)
        u1.w_magnet[k] = u->w_magnet[k] + u->wdot_magnet[k] * step_s;
    out->step_s = step_s;
    vehicle_core(v, out->y, &u1, x_car_end_m, &out->core);
}

/* secant_rates: the secants of gap, force and acc over the step ahead. A receiver needs the
 * signal's path through the next step, not its slope now: a magnet crossing a support within
 * the step changes the surface slope there, and a generic master reads these outputs before
 * any new input arrives; the secant of the vehicle's own lookahead carries both. */
static void secant_rates(const Core *core, const Lookahead *ahead, double *gap_rate, double *force_rate,
                         double *acc_rate)
{
    const double h = ahead->step_s;
    for (int c = 0; c < N_CIR; c++) {
        gap_rate[c] = (ahead->core.gap[c] - core->gap[c]) / h;
        acc_rate[c] = (ahead->core.acc[c] - core->acc[c]) / h;
    }
    for (int k = 0; k < N_MAG; k++)
        force_rate[k] = (ahead->core.force[k] - core->force[k]) / h;
}

/* derivative_rates: the rate outputs as time derivatives now (rates_now_kernel) */
static void derivative_rates(const Vehicle *v, const Core *core, const double y[STATE_SIZE], const VehicleInputs *u,
                             double *gap_rate, double *force_rate, double *acc_rate)
{
    vehicle_rates_now(v, y, core->qdd, core->airgap, core->gap, core->sensor_rate, core->magnet_rate, u->wdot_magnet,
                      u->wdot_sensor, u->voltage, gap_rate, force_rate, acc_rate);
}

/* _core_outputs, written into the output variables */
static void update_core(Instance *inst, VehicleFmu *m, const Vehicle *v)
{
    Core *c = &m->core;
    vehicle_core(v, m->y, inputs_now(inst, m), car_position(inst, m, inst->t), c);
    memcpy(m->force, c->force, sizeof c->force);
    memcpy(m->x_magnet, c->x_magnet, sizeof c->x_magnet);
    memcpy(m->airgap, c->airgap, sizeof c->airgap);
    memcpy(m->x_sensor, c->x_sensor, sizeof c->x_sensor);
    memcpy(m->gap, c->gap, sizeof c->gap);
    memcpy(m->acc, c->acc, sizeof c->acc);
    memcpy(m->current, c->current, sizeof c->current);
    memcpy(m->bogie_acc, c->bogie_acc, sizeof c->bogie_acc);
    *m->carbody_acc = c->carbody_acc;
    *m->carbody_pitch_acc = c->carbody_pitch_acc;
    *m->contact_magnet = c->contact_magnet;
    m->have_core = 1;
}

/* _rates: the secants of the lookahead (of the size of the last step), or the derivatives */
static void update_rates(Instance *inst, VehicleFmu *m, const Vehicle *v)
{
    const VehicleInputs *u = inputs_now(inst, m);
    if (fmu_secant_rates(inst) == 1) {
        if (!m->have_ahead) {
            double h = inst->step_hint;
            look_ahead(v, m->y, u, car_position(inst, m, inst->t + h), h, *m->max_substep, &m->ahead);
            m->have_ahead = 1;
        }
        secant_rates(&m->core, &m->ahead, m->gap_rate, m->force_rate, m->acc_rate);
    } else {
        derivative_rates(v, &m->core, m->y, u, m->gap_rate, m->force_rate, m->acc_rate);
    }
    m->have_rates = 1;
}

/* --- the model_* functions of the layer -------------------------------------------------------------- */
void *model_create(Instance *inst)
{
    VehicleFmu *m = calloc(1, sizeof *m);
    int ok = 1;
    if (!m) {
        fmu_log_error(inst, "%s: out of memory", inst->name);
        return NULL;
    }
    for (int i = 0; i < N_SCALAR_PARAMS; i++)
        ok &= (m->scalar[i] = fmu_real(inst, SCALAR_PARAMS[i].name, 0)) != NULL;
    for (int g = 0; g < N_GEOMETRY_PARAMS; g++)
        ok &= (m->geometry[g] = fmu_real(inst, GEOMETRY_PARAMS[g].name, GEOMETRY_PARAMS[g].n)) != NULL;
    m->em_model = fmu_string_ref(inst, "em_model");
    ok &= m->em_model != (fmi2ValueReference)-1;
    ok &= (m->speed = fmu_real(inst, "speed", 0)) != NULL;
    ok &= (m->x_car0 = fmu_real(inst, "x_car0", 0)) != NULL;
    ok &= (m->max_substep = fmu_real(inst, "max_substep", 0)) != NULL;
    ok &= fmu_string_ref(inst, "rate_outputs") != (fmi2ValueReference)-1;
    /* inputs: each value with a rate follows value + rate (t - t_set) until it is set again */
    ok &= (m->voltage = fmu_real(inst, "voltage", N_CIR)) != NULL;
    ok &= (m->voltage_rate = fmu_real(inst, "voltage_rate", N_CIR)) != NULL;
    ok &= (m->w_magnet = fmu_real(inst, "w_magnet", N_MAG)) != NULL;
    ok &= (m->wdot_magnet = fmu_real(inst, "wdot_magnet", N_MAG)) != NULL;
    ok &= (m->w_sensor = fmu_real(inst, "w_sensor", N_CIR)) != NULL;
    ok &= (m->wdot_sensor = fmu_real(inst, "wdot_sensor", N_CIR)) != NULL;
    /* outputs */
    ok &= (m->force = fmu_real(inst, "force", N_MAG)) != NULL;
    ok &= (m->force_rate = fmu_real(inst, "force_rate", N_MAG)) != NULL;
    ok &= (m->x_magnet = fmu_real(inst, "x_magnet", N_MAG)) != NULL;
    ok &= (m->airgap = fmu_real(inst, "airgap", N_MAG)) != NULL;
    ok &= (m->x_sensor = fmu_real(inst, "x_sensor", N_CIR)) != NULL;
    ok &= (m->gap = fmu_real(inst, "gap", N_CIR)) != NULL;
    ok &= (m->gap_rate = fmu_real(inst, "gap_rate", N_CIR)) != NULL;
    ok &= (m->acc = fmu_real(inst, "acc", N_CIR)) != NULL;
    ok &= (m->acc_rate = fmu_real(inst, "acc_rate", N_CIR)) != NULL;
    ok &= (m->current = fmu_real(inst, "current", N_CIR)) != NULL;
    ok &= (m->bogie_acc = fmu_real(inst, "bogie_acc", N_BOG)) != NULL;
    ok &= (m->carbody_acc = fmu_real(inst, "carbody_acc", 0)) != NULL;
    ok &= (m->carbody_pitch_acc = fmu_real(inst, "carbody_pitch_acc", 0)) != NULL;
    ok &= (m->contact_magnet = fmu_real(inst, "contact_magnet", 0)) != NULL;
    if (ok) {
        m->sig_voltage = fmu_add_signal(inst, "voltage", "voltage_rate", NULL, N_CIR);
        m->sig_w_magnet = fmu_add_signal(inst, "w_magnet", "wdot_magnet", "wdot_magnet_step2", N_MAG);
        m->sig_w_sensor = fmu_add_signal(inst, "w_sensor", "wdot_sensor", "wdot_sensor_step2", N_CIR);
        ok = m->sig_voltage >= 0 && m->sig_w_magnet >= 0 && m->sig_w_sensor >= 0;
        /* the surface's rates (RATE_REQUIRED of the Python): without them the vehicle is lost */
        fmu_require_rate(inst, m->sig_w_magnet, "w_magnet", "wdot_magnet");
        fmu_require_rate(inst, m->sig_w_sensor, "w_sensor", "wdot_sensor");
    }
    ok = ok && fmu_mark_rate_outputs(inst, "gap_rate", N_CIR) == 0 &&
         fmu_mark_rate_outputs(inst, "force_rate", N_MAG) == 0 && fmu_mark_rate_outputs(inst, "acc_rate", N_CIR) == 0;
    if (!ok) {
        free(m);
        return NULL;
    }
    return m;
}

void model_free(Instance *inst, void *model)
{
    VehicleFmu *m = model;
    (void)inst;
    if (m)
        free(m->em_model_text);
    free(m);
}

void model_parameters_changed(Instance *inst, void *model)
{
    VehicleFmu *m = model;
    (void)inst;
    m->have_params = 0; /* derived matrices must be rebuilt */
    drop_outputs(m);
}

int model_parameter_problems(Instance *inst, void *model)
{
    VehicleFmu *m = model;
    VehicleParams p;
    Problems problems;
    if (!strip_lower(m, fmu_string_value(inst, m->em_model))) {
        fmu_log_error(inst, "%s: out of memory", inst->name);
        return 1;
    }
    build_params(m, &p);
    parameter_problems(m, &p, &problems);
    for (int i = 0; i < problems.n; i++)
        fmu_bad_parameter(inst, "%s", problems.text[i]);
    return problems.n;
}

void model_inputs_changed(Instance *inst, void *model, int signal)
{
    VehicleFmu *m = model;
    (void)inst;
    /* docs/interface.md: w_magnet, w_sensor reach nearly every output (the cached core); every
     * input reaches the rate outputs (through the lookahead). The layer names the signal, not
     * whether its value or its rate changed: a new rate of w drops the core too, which then
     * comes out the same (the rate was folded into the value first). */
    m->have_u_now = 0;
    if (signal < 0 || signal == m->sig_w_magnet || signal == m->sig_w_sensor)
        drop_outputs(m);
    else
        m->have_ahead = m->have_rates = 0;
}

fmi2Status model_update_outputs(Instance *inst, void *model, int with_rates)
{
    VehicleFmu *m = model;
    const Vehicle *v;
    if (m->have_core && (m->have_rates || !with_rates))
        return fmi2OK;
    if (!(v = params(inst, m)))
        return fmi2Error;
    if (!m->have_core)
        update_core(inst, m, v);
    if (with_rates && !m->have_rates)
        update_rates(inst, m, v);
    return fmi2OK;
}

fmi2Status model_do_step(Instance *inst, void *model, double t, double h)
{
    VehicleFmu *m = model;
    const Vehicle *v;
    const VehicleInputs *u;
    double y[STATE_SIZE], w_end[N_MAG], gap[N_MAG];
    int hit;

    fmu_check_wiring(inst, t, h); /* first, as the Python's do_step */
    v = params(inst, m);
    if (!v)
        return fmi2Error;
    u = inputs_now(inst, m); /* the inputs of this step, at its start */
    if (m->have_ahead && m->ahead.step_s == h && t == inst->t)
        memcpy(y, m->ahead.y, sizeof y); /* the lookahead of the rate outputs was this very step */
    else
        vehicle_advance(v, m->y, u, h, fmu_substeps(h, *m->max_substep), y);
    inst->step_hint = h; /* as the Python: the step is the next one's hint even when rejected */
    for (int i = 0; i < STATE_SIZE; i++)
        if (!isfinite(y[i])) {
            fmu_log_error(inst, "t = %.6f s: vehicle state became non-finite; step rejected", t + h);
            return fmi2Discard;
        }
    /* only the magnet gaps are needed here (the inputs usually change before any read), on the
     * surface as it stood at the end of the step (the line the step followed) */
    for (int k = 0; k < N_MAG; k++)
        w_end[k] = u->w_magnet[k] + u->wdot_magnet[k] * h;
    memcpy(m->y, y, sizeof y);
    inst->t = t + h;
    drop_outputs(m);
    vehicle_magnet_gap(v, y, w_end, gap);
    hit = first_contact(v, gap);
    if (hit) {
        int j = (hit - 1) / 4 + 1;
        double x = car_position(inst, m, inst->t) + v->m.magnet_x_m[hit - 1];
        fmu_log_error(inst, "t = %.6f s: magnet %d (bogie %d) touched the rail at x = %.3f m (total gap <= 0)", inst->t,
                      hit, j, x);
        return fmi2Discard;
    }
    return fmi2OK;
}

/* --- FMU state: the layer keeps every variable, the times and the step hint; here the 28 states */
size_t model_state_size(Instance *inst, void *model)
{
    (void)inst;
    (void)model;
    return STATE_SIZE;
}

void model_state_save(Instance *inst, void *model, double *out)
{
    (void)inst;
    memcpy(out, ((VehicleFmu *)model)->y, STATE_SIZE * sizeof *out);
}

fmi2Status model_state_restore(Instance *inst, void *model, const double *in, size_t n)
{
    VehicleFmu *m = model;
    if (n != STATE_SIZE) {
        fmu_log_error(inst, "%s: the FMU state holds %u vehicle states, not %d", inst->name, (unsigned)n, STATE_SIZE);
        return fmi2Error;
    }
    memcpy(m->y, in, sizeof m->y);
    drop_outputs(m);
    return fmi2OK;
}
