/* The FMI 2.0 co-simulation layer shared by the native maglev FMUs (C99, libc and libm only).
 *
 * The C twin of fmus/maglev_fmu_support.py (class MaglevSlave): one instance holds every FMI
 * variable (parameters, inputs, outputs) in arrays indexed by value reference, the time, the
 * step hint and the input signals; a model (one per binary, as in the Modelica Reference-FMUs)
 * keeps only its own internal state and derived data, behind the model_* functions it defines.
 *
 * The variables themselves (names, value references, types, causality, start values) are
 * those of the Python FMU's modelDescription.xml: fmus/native/build.py writes them into the
 * generated header maglev_fmu_variables.h (MODEL_VARIABLES), so the two kinds of FMU have one
 * interface by construction. A model finds its variables by name at model_create
 * (fmu_real, fmu_integer, ...); a name the table lacks makes fmi2Instantiate fail, saying which.
 *
 * Inputs with rates are signals in time (InputSignal in the Python layer): a value array, its
 * rate array and maybe a second rate (the slope after one step hint); each element remembers
 * the time it was set. fmu_effective_input() is MaglevSlave.effective_input().
 */
#ifndef MAGLEV_FMU_SUPPORT_H
#define MAGLEV_FMU_SUPPORT_H

#include <stddef.h>

#include "fmi2Functions.h"

#define FMU_MAX_SIGNALS 4

typedef enum { VAR_REAL, VAR_INTEGER, VAR_BOOLEAN, VAR_STRING } VarType;
typedef enum { CAUSALITY_PARAMETER, CAUSALITY_INPUT, CAUSALITY_OUTPUT, CAUSALITY_OTHER } Causality;

/* one row of the generated table MODEL_VARIABLES (from the Python FMU's modelDescription.xml) */
typedef struct {
    fmi2ValueReference vr;
    const char *name;
    VarType type;
    Causality causality;
    const char *start; /* the start value as written in the XML, NULL if none */
} VariableInfo;

/* An input array with a rate (and maybe a second rate): InputSignal of the Python layer. */
typedef struct {
    double *value;      /* the n values as set (in Instance.real) */
    double *rate;       /* their rates [unit/s] */
    double *rate2;      /* the rates over the step after the next, or NULL */
    double *times;      /* (n,) the time each element was set [s] (owned by the instance) */
    /* [s] a time at which every element's time is known to be it (NAN: not known): setting a
     * rate then needs no scan of the n times (masters set one value per call); set by the
     * layer where it writes times, NAN where it writes other times than inst->t */
    double current_t;
    fmi2ValueReference value_vr, rate_vr, rate2_vr; /* first value reference of each array */
    int n;
    /* fmu_check_wiring (MaglevSlave.check_wiring): the rate must be connected; names for the warning */
    const char *required_value, *required_rate; /* NULL: not checked */
    int wiring_done;      /* the rate was seen non-zero, or the warning given */
    double *wiring_start; /* (n,) the values at the first check, NULL before it */
} Signal;

typedef enum { STATE_INSTANTIATED, STATE_INITIALIZATION, STATE_STEP, STATE_TERMINATED, STATE_ERROR } InstanceState;

typedef struct Instance {
    char *name;
    fmi2CallbackFunctions callbacks;
    int logging_on;
    char *resources; /* local path of resources/ (no trailing slash), NULL if none given */
    InstanceState state;
    double t0, t;     /* start time and current time [s] */
    double step_hint; /* the step the FMU expects next: its last one (DEFAULT_STEP_S before the first) */
    /* every variable, indexed by value reference (one array per type; unused entries stay 0) */
    size_t n_refs;  /* largest value reference + 1 */
    double *real;
    int *integer;
    int *boolean;
    char **string;  /* owned copies */
    unsigned char *kind; /* per value reference: 0 none, else 1 + Causality */
    unsigned char *is_rate_output; /* per value reference: an output of model_update_outputs(with_rates = 1) */
    Signal signals[FMU_MAX_SIGNALS];
    int n_signals;
    int step_warned; /* fmu_check_wiring warned of the communication step */
    void *model;
} Instance;

#define DEFAULT_STEP_S 1e-3
/* [s] the largest communication step measured stable in a generic (Jacobi) master (STABLE_STEP_S
 * of fmus/maglev_fmu_support.py, docs/interface.md "Measured") */
#define FMU_STABLE_STEP_S 1e-3

/* --- what a model uses ------------------------------------------------------------------- */
/* The Real variable `name` (n == 0) or the array `name[1]..name[n]` (consecutive value
 * references, checked): a pointer into Instance.real, valid for the instance's life. NULL (and
 * a logged error) if the table has no such variables. */
double *fmu_real(Instance *inst, const char *name, int n);
int *fmu_integer(Instance *inst, const char *name);
int *fmu_boolean(Instance *inst, const char *name);
/* The value reference of the String variable `name` (read it with fmu_string_value); or
 * (fmi2ValueReference)-1 and a logged error. */
fmi2ValueReference fmu_string_ref(Instance *inst, const char *name);
const char *fmu_string_value(const Instance *inst, fmi2ValueReference vr);
/* Declare the input signal value/rate(/rate2, NULL if none) of n elements; returns its index. */
int fmu_add_signal(Instance *inst, const char *value, const char *rate, const char *rate2, int n);
/* Mark the outputs `name[1..n]` (n == 0: scalar) as rate outputs: a getReal that reads one asks
 * model_update_outputs for them (with_rates = 1), any other read only for the rest. */
int fmu_mark_rate_outputs(Instance *inst, const char *name, int n);
/* The signal's rate must be connected: fmu_check_wiring warns if `value` moves while `rate` stays 0. */
void fmu_require_rate(Instance *inst, int signal, const char *value, const char *rate);
/* MaglevSlave.check_wiring: the warnings of a wrong wiring, once each; called at the start of a step. */
void fmu_check_wiring(Instance *inst, double t, double h);

/* MaglevSlave.effective_input: the signal's values at the current time into out (n,):
 * u + udot e, e = t - t_set (with a second rate: u + udot min(e, H) + udot2 max(e - H, 0), H the
 * step hint). */
void fmu_effective_input(const Instance *inst, int signal, double *out);
/* MaglevSlave.effective_rate: the slope from now on (the second rate where more than half a
 * step hint has elapsed since the element was set). */
void fmu_effective_rate(const Instance *inst, int signal, double *out);
/* 1 when every element of the signal was set at the current time (effective = as set). */
int fmu_signal_is_current(const Instance *inst, int signal);
/* 1 when every signal is current (MaglevSlave.inputs_are_current). */
int fmu_inputs_are_current(const Instance *inst);
/* "secant" (1) or "derivative" (0) of the String parameter rate_outputs; -1 if it has another value. */
int fmu_secant_rates(const Instance *inst);

/* Messages through the host's logger: errors and warnings always (with the reason of a
 * failure), others only with logging on. printf-style. */
void fmu_log(const Instance *inst, fmi2Status status, const char *fmt, ...);
#define fmu_log_error(inst, ...) fmu_log((inst), fmi2Error, __VA_ARGS__)
/* "<instance name>: bad parameter: <text>" with status fmi2Error, as the Python layer's
 * exit_initialization_mode logs it; for model_parameter_problems. */
void fmu_bad_parameter(const Instance *inst, const char *fmt, ...);
/* "<resources>/<relative>" into buf; 0 if there are no resources or it does not fit. */
int fmu_resource_path(const Instance *inst, const char *relative, char *buf, size_t size);
/* support.substeps: equal RK4 sub-steps so that none is longer than max_substep_s. */
int fmu_substeps(double step_s, double max_substep_s);
/* Python's repr() of a float ("0.001", "19000.0", "1e-05", "-0.0", "nan", "-inf": the shortest
 * text that reads back) and of a str (quoted and escaped as Python does) into buf, cut to size:
 * for the messages that quote parameter values as the Python FMUs do. */
void fmu_repr_float(double x, char *buf, size_t size);
void fmu_repr_str(const char *s, char *buf, size_t size);

/* --- what each model defines (one model per binary) -------------------------------------------
 * model_create: allocate the model, find its variables, declare its signals and rate outputs;
 *   NULL after logging why.
 * model_parameters_changed: a parameter was set or a state brought other parameters: drop
 *   derived data (matrices, geometry, profile) and cached outputs.
 * model_parameter_problems: fmu_bad_parameter() for every impossible parameter, with the texts of
 *   the Python FMU's _parameter_problems(); return how many (called by exitInitializationMode,
 *   which then fails; the model also refuses to step or evaluate with such parameters).
 * model_inputs_changed: input signal `signal` changed (-1: any): drop the outputs it reaches.
 * model_update_outputs: write the outputs at the current time into Instance.real (all but the
 *   rate outputs; with with_rates also those); the model caches them until a hook drops them.
 * model_do_step: one communication step from t of h [s]; for a rejected step (a non-finite
 *   state, a magnet on the rail) fmi2Discard after logging why, as pythonfmu returns for a
 *   do_step that returns False; fmi2Error (logged) if it cannot step at all (bad parameters,
 *   out of memory).
 * model_state_size/save/restore: the model's internal state as doubles (FMU state snapshots);
 *   restore gets what save wrote (n doubles), after the layer restored the variables. */
void *model_create(Instance *inst);
void model_free(Instance *inst, void *model);
void model_parameters_changed(Instance *inst, void *model);
int model_parameter_problems(Instance *inst, void *model);
void model_inputs_changed(Instance *inst, void *model, int signal);
fmi2Status model_update_outputs(Instance *inst, void *model, int with_rates);
fmi2Status model_do_step(Instance *inst, void *model, double t, double h);
size_t model_state_size(Instance *inst, void *model);
void model_state_save(Instance *inst, void *model, double *out);
fmi2Status model_state_restore(Instance *inst, void *model, const double *in, size_t n);

#endif
