/* A levitation controller FMU as another tool exports one: plain C99 against the FMI 2.0
 * headers, a hand-written modelDescription.xml beside it, nothing of the maglev project.
 * Written in the style of the Modelica Reference-FMUs (one instance struct, the FMI calls
 * straight on it); tests/test_own_controller.py compiles it with the system C compiler:
 *
 *   cc -std=c99 -shared -fPIC -I fmus/native/fmi2 -o VendorPdController.so vendor_pd_controller.c -lm
 *
 * and zips it with modelDescription.xml as binaries/linux64/VendorPdController.so.
 *
 * Eight channels, one per magnet circuit. Channel c reads the sensor's absolute acceleration
 * acc[c] [m/s2, down +] and air-gap deviation gap[c] [m, + = larger gap] and outputs the
 * voltage deviation voltage[c] [V]:
 *
 *   v = kp g + kd (g - x_f) / Tf + ka a,      x_f' = (g - x_f) / Tf
 *
 * a PD law on the gap with a filtered differentiator, plus acceleration feedback (the law of
 * examples/controller_fmu/maglev_example_pd_controller.py). voltage[c] depends directly on
 * acc[c] and gap[c]. The parameters' defaults are compiled in (DEFAULT_KP .. DEFAULT_TF): like
 * most compiled FMUs it does not read the start values of its modelDescription.xml, only the
 * values a host sets. It can get and set its state (canGetAndSetFMUstate), not serialise it.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MODEL_GUID "{6f1c3a52-9d0e-4b7a-8f21-3c5e7d9a0b14}"
#define N_CHANNELS 8

#ifndef DEFAULT_KP
#define DEFAULT_KP 20000.0 /* V/m */
#endif
#ifndef DEFAULT_KD
#define DEFAULT_KD 1000.0 /* V.s/m */
#endif
#ifndef DEFAULT_KA
#define DEFAULT_KA 10.0 /* V.s2/m */
#endif
#ifndef DEFAULT_TF
#define DEFAULT_TF 0.002 /* s */
#endif

/* value references, as in modelDescription.xml */
enum { VR_KP = 0, VR_KD = 1, VR_KA = 2, VR_TF = 3, VR_ACC = 10, VR_GAP = 20, VR_VOLTAGE = 30 };

typedef enum { INSTANTIATED, INITIALISATION, STEPPING, TERMINATED } Phase;

/* everything a state rollback must restore */
typedef struct {
    double kp, kd, ka, tf;
    double acc[N_CHANNELS], gap[N_CHANNELS];
    double x_f[N_CHANNELS]; /* the filtered gap of each channel [m] */
    double time;
    Phase phase;
} ModelState;

typedef struct {
    ModelState s;
    char name[128];
    fmi2CallbackLogger logger;
    fmi2ComponentEnvironment environment;
} Instance;

static void say(Instance *m, fmi2Status status, const char *format, ...)
{
    char text[512];
    va_list args;
    if (m->logger == NULL) return;
    va_start(args, format);
    vsnprintf(text, sizeof text, format, args);
    va_end(args);
    m->logger(m->environment, m->name, status, status == fmi2OK ? "logAll" : "logStatusError", "%s", text);
}

static double voltage(const ModelState *s, int c)
{
    double g = s->gap[c];
    return s->kp * g + s->kd * (g - s->x_f[c]) / s->tf + s->ka * s->acc[c];
}

/* the variable a value reference names, or NULL */
static double *real_variable(ModelState *s, fmi2ValueReference vr)
{
    switch (vr) {
    case VR_KP: return &s->kp;
    case VR_KD: return &s->kd;
    case VR_KA: return &s->ka;
    case VR_TF: return &s->tf;
    default: break;
    }
    if (vr >= VR_ACC && vr < VR_ACC + N_CHANNELS) return &s->acc[vr - VR_ACC];
    if (vr >= VR_GAP && vr < VR_GAP + N_CHANNELS) return &s->gap[vr - VR_GAP];
    return NULL;
}

/* --- common functions ------------------------------------------------------------------ */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String categories[])
{
    (void)c; (void)on; (void)n; (void)categories;
    return fmi2OK;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible, fmi2Boolean logging)
{
    Instance *m;
    int k;
    (void)resources; (void)visible; (void)logging;
    if (type != fmi2CoSimulation || guid == NULL || strcmp(guid, MODEL_GUID) != 0) {
        if (functions != NULL && functions->logger != NULL)
            functions->logger(functions->componentEnvironment, name, fmi2Error, "logStatusError",
                              "fmi2Instantiate: a co-simulation FMU with GUID %s", MODEL_GUID);
        return NULL;
    }
    m = (Instance *)calloc(1, sizeof *m);
    if (m == NULL) return NULL;
    snprintf(m->name, sizeof m->name, "%s", name ? name : "controller");
    m->logger = functions ? functions->logger : NULL;
    m->environment = functions ? functions->componentEnvironment : NULL;
    m->s.kp = DEFAULT_KP;
    m->s.kd = DEFAULT_KD;
    m->s.ka = DEFAULT_KA;
    m->s.tf = DEFAULT_TF;
    for (k = 0; k < N_CHANNELS; k++) m->s.acc[k] = m->s.gap[k] = m->s.x_f[k] = 0.0;
    m->s.phase = INSTANTIATED;
    return m;
}

void fmi2FreeInstance(fmi2Component c) { free(c); }

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolerance_defined, fmi2Real tolerance, fmi2Real start,
                               fmi2Boolean stop_defined, fmi2Real stop)
{
    (void)tolerance_defined; (void)tolerance; (void)stop_defined; (void)stop;
    ((Instance *)c)->s.time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    ((Instance *)c)->s.phase = INITIALISATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    Instance *m = (Instance *)c;
    if (!(m->s.tf > 0.0) || !isfinite(m->s.kp) || !isfinite(m->s.kd) || !isfinite(m->s.ka)) {
        say(m, fmi2Error, "bad parameters: kp = %g, kd = %g, ka = %g, Tf = %g (Tf > 0)", m->s.kp, m->s.kd, m->s.ka, m->s.tf);
        return fmi2Error;
    }
    m->s.phase = STEPPING;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    ((Instance *)c)->s.phase = TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c)
{
    Instance *m = (Instance *)c;
    memset(&m->s, 0, sizeof m->s);
    m->s.kp = DEFAULT_KP;
    m->s.kd = DEFAULT_KD;
    m->s.ka = DEFAULT_KA;
    m->s.tf = DEFAULT_TF;
    m->s.phase = INSTANTIATED;
    return fmi2OK;
}

/* --- values ------------------------------------------------------------------------------ */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real value[])
{
    Instance *m = (Instance *)c;
    size_t i;
    for (i = 0; i < n; i++) {
        double *v = real_variable(&m->s, vr[i]);
        if (v != NULL) {
            value[i] = *v;
        } else if (vr[i] >= VR_VOLTAGE && vr[i] < VR_VOLTAGE + N_CHANNELS) {
            value[i] = voltage(&m->s, (int)(vr[i] - VR_VOLTAGE));
        } else {
            say(m, fmi2Error, "fmi2GetReal: no Real variable with value reference %u", (unsigned)vr[i]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real value[])
{
    Instance *m = (Instance *)c;
    size_t i;
    for (i = 0; i < n; i++) {
        double *v = real_variable(&m->s, vr[i]);
        if (v == NULL) {
            say(m, fmi2Error, "fmi2SetReal: value reference %u is not an input or parameter", (unsigned)vr[i]);
            return fmi2Error;
        }
        if (vr[i] < VR_ACC && m->s.phase == STEPPING) {
            say(m, fmi2Error, "fmi2SetReal: parameter %u is fixed after initialisation", (unsigned)vr[i]);
            return fmi2Error;
        }
        *v = value[i];
    }
    return fmi2OK;
}

static fmi2Status no_variables(Instance *m, size_t n, const char *what)
{
    if (n == 0) return fmi2OK;
    say(m, fmi2Error, "%s: this FMU has no such variables", what);
    return fmi2Error;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer value[])
{
    (void)vr; (void)value;
    return no_variables((Instance *)c, n, "fmi2GetInteger");
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean value[])
{
    (void)vr; (void)value;
    return no_variables((Instance *)c, n, "fmi2GetBoolean");
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String value[])
{
    (void)vr; (void)value;
    return no_variables((Instance *)c, n, "fmi2GetString");
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer value[])
{
    (void)vr; (void)value;
    return no_variables((Instance *)c, n, "fmi2SetInteger");
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean value[])
{
    (void)vr; (void)value;
    return no_variables((Instance *)c, n, "fmi2SetBoolean");
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String value[])
{
    (void)vr; (void)value;
    return no_variables((Instance *)c, n, "fmi2SetString");
}

/* --- FMU state ---------------------------------------------------------------------------- */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    Instance *m = (Instance *)c;
    if (*state == NULL) *state = malloc(sizeof(ModelState));
    if (*state == NULL) return fmi2Error;
    memcpy(*state, &m->s, sizeof(ModelState));
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state)
{
    memcpy(&((Instance *)c)->s, state, sizeof(ModelState));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    (void)c;
    free(*state);
    *state = NULL;
    return fmi2OK;
}

static fmi2Status not_supported(fmi2Component c, const char *what)
{
    say((Instance *)c, fmi2Error, "%s is not supported", what);
    return fmi2Error;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size)
{
    (void)state; (void)size;
    return not_supported(c, "fmi2SerializedFMUstateSize");
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte bytes[], size_t size)
{
    (void)state; (void)bytes; (void)size;
    return not_supported(c, "fmi2SerializeFMUstate");
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte bytes[], size_t size, fmi2FMUstate *state)
{
    (void)bytes; (void)size; (void)state;
    return not_supported(c, "fmi2DeSerializeFMUstate");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference unknown[], size_t n_unknown,
                                        const fmi2ValueReference known[], size_t n_known, const fmi2Real dv_known[],
                                        fmi2Real dv_unknown[])
{
    (void)unknown; (void)n_unknown; (void)known; (void)n_known; (void)dv_known; (void)dv_unknown;
    return not_supported(c, "fmi2GetDirectionalDerivative");
}

/* --- co-simulation ------------------------------------------------------------------------ */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer order[],
                                       const fmi2Real value[])
{
    (void)vr; (void)n; (void)order; (void)value;
    return not_supported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer order[],
                                        fmi2Real value[])
{
    (void)vr; (void)n; (void)order; (void)value;
    return not_supported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior_state)
{
    Instance *m = (Instance *)c;
    double decay;
    int k;
    (void)no_prior_state;
    if (m->s.phase != STEPPING || !(h > 0.0)) {
        say(m, fmi2Error, "fmi2DoStep(t = %g, h = %g): not initialised, or h <= 0", t, h);
        return fmi2Error;
    }
    /* the filter, advanced exactly for the gap held at its value over the step */
    decay = exp(-h / m->s.tf);
    for (k = 0; k < N_CHANNELS; k++) m->s.x_f[k] = m->s.gap[k] + (m->s.x_f[k] - m->s.gap[k]) * decay;
    m->s.time = t + h;
    return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) { return not_supported(c, "fmi2CancelStep"); }

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Status *value)
{
    (void)kind; (void)value;
    return not_supported(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Real *value)
{
    Instance *m = (Instance *)c;
    if (kind == fmi2LastSuccessfulTime) {
        *value = m->s.time;
        return fmi2OK;
    }
    return not_supported(c, "fmi2GetRealStatus of this kind");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Integer *value)
{
    (void)kind; (void)value;
    return not_supported(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind kind, fmi2Boolean *value)
{
    (void)kind; (void)value;
    return not_supported(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind kind, fmi2String *value)
{
    (void)kind; (void)value;
    return not_supported(c, "fmi2GetStringStatus");
}
