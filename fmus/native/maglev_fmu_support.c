/* The FMI 2.0 co-simulation layer of the native maglev FMUs: the C twin of the MaglevSlave class
 * of fmus/maglev_fmu_support.py (see maglev_fmu_support.h for the design).
 *
 * The FMI functions live here; the physics lives in the model's files, behind the model_*
 * functions. The variables come from the generated maglev_fmu_variables.h (fmus/native/build.py
 * writes it from the Python FMU's modelDescription.xml), so the interface of a native FMU is the
 * Python FMU's, value reference for value reference.
 */
#include "maglev_fmu_support.h"

#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "maglev_fmu_variables.h" /* MODEL_IDENTIFIER, MODEL_GUID, MODEL_VARIABLES, N_MODEL_VARIABLES */

#define NO_REF ((fmi2ValueReference)-1)
#define LOG_TEXT_MAX 2048
#define START_VALUES_FILE "start_values.json"
#define STATE_MAGIC "MAGLEVST"
#define STATE_VERSION 1

/* Where a value reference sits in the input signals: its signal, which array, which element. */
typedef enum { ROLE_NONE, ROLE_VALUE, ROLE_RATE } SignalRole;

typedef struct {
    signed char signal; /* -1: not part of a signal */
    unsigned char role; /* SignalRole */
    int index;
} SignalSlot;

/* The per-instance data the header does not show: kept behind Instance.model's neighbour. */
typedef struct {
    Instance pub;
    SignalSlot *slot;                /* per value reference */
    fmi2ValueReference rate_outputs; /* the String parameter rate_outputs, or NO_REF */
    int model_ready;                 /* model_create succeeded */
} InstanceData;

/* A snapshot of an instance: fmi2GetFMUstate. */
typedef struct {
    double t0, t, step_hint;
    double *real;
    int *integer;
    int *boolean;
    char **string;
    double *signal_times; /* every signal's set times, one after the other */
    double *model;
    size_t n_model;
    size_t n_refs;
} Snapshot;

static const VariableInfo *find_variable(const char *name) {
    for (size_t i = 0; i < N_MODEL_VARIABLES; i++)
        if (strcmp(MODEL_VARIABLES[i].name, name) == 0) return &MODEL_VARIABLES[i];
    return NULL;
}

static char *copy_text(const char *text) {
    size_t n = strlen(text ? text : "") + 1;
    char *out = malloc(n);
    if (out) memcpy(out, text ? text : "", n);
    return out;
}

/* --- logging --------------------------------------------------------------------------------- */
static void log_text(const Instance *inst, fmi2Status status, const char *text) {
    if (!inst->callbacks.logger) return;
    if (status == fmi2OK && !inst->logging_on) return;
    /* the host reads the message as a printf format: every '%' doubled */
    char escaped[2 * LOG_TEXT_MAX + 1];
    size_t k = 0;
    for (const char *c = text; *c && k + 2 < sizeof escaped; c++) {
        escaped[k++] = *c;
        if (*c == '%') escaped[k++] = '%';
    }
    escaped[k] = '\0';
    const char *category = status == fmi2Error     ? "logStatusError"
                           : status == fmi2Fatal   ? "logStatusFatal"
                           : status == fmi2Warning ? "logStatusWarning"
                           : status == fmi2Discard ? "logStatusDiscard"
                                                   : "logAll";
    inst->callbacks.logger(inst->callbacks.componentEnvironment, inst->name, status, category, escaped);
}

void fmu_log(const Instance *inst, fmi2Status status, const char *fmt, ...) {
    char text[LOG_TEXT_MAX];
    va_list args;
    va_start(args, fmt);
    vsnprintf(text, sizeof text, fmt, args);
    va_end(args);
    log_text(inst, status, text);
}

void fmu_bad_parameter(const Instance *inst, const char *fmt, ...) {
    char text[LOG_TEXT_MAX];
    va_list args;
    va_start(args, fmt);
    vsnprintf(text, sizeof text, fmt, args);
    va_end(args);
    fmu_log(inst, fmi2Error, "%s: bad parameter: %s", inst->name, text);
}

/* --- Python's repr of a float and of a str, for the messages -------------------------------- */
void fmu_repr_float(double x, char *buf, size_t size) {
    char tmp[40], digits[24];
    int n_digits = 0, exponent;
    if (size == 0) return;
    if (isnan(x)) {
        snprintf(buf, size, "nan");
        return;
    }
    if (isinf(x)) {
        snprintf(buf, size, x < 0 ? "-inf" : "inf");
        return;
    }
    if (x == 0.0) {
        snprintf(buf, size, signbit(x) ? "-0.0" : "0.0");
        return;
    }
    /* the shortest %.Ne that reads back as x has the digits of Python's repr (the nearest of
     * the shortest) */
    for (int precision = 0; precision < 17; precision++) {
        snprintf(tmp, sizeof tmp, "%.*e", precision, x);
        if (strtod(tmp, NULL) == x) break;
    }
    const char *c = tmp;
    int negative = *c == '-';
    if (negative) c++;
    for (; *c && *c != 'e'; c++)
        if (isdigit((unsigned char)*c)) digits[n_digits++] = *c;
    while (n_digits > 1 && digits[n_digits - 1] == '0') n_digits--;
    digits[n_digits] = '\0';
    exponent = atoi(c + 1);
    /* float_repr_style 'short': positional for 1e-4 <= |x| < 1e16, else with an exponent */
    int decpt = exponent + 1;
    char out[64];
    size_t k = 0;
    if (negative) out[k++] = '-';
    if (decpt > -4 && decpt <= 16) {
        if (decpt <= 0) {
            out[k++] = '0';
            out[k++] = '.';
            for (int i = 0; i < -decpt; i++) out[k++] = '0';
            for (int i = 0; i < n_digits; i++) out[k++] = digits[i];
        } else if (decpt >= n_digits) {
            for (int i = 0; i < n_digits; i++) out[k++] = digits[i];
            for (int i = n_digits; i < decpt; i++) out[k++] = '0';
            out[k++] = '.';
            out[k++] = '0';
        } else {
            for (int i = 0; i < n_digits; i++) {
                if (i == decpt) out[k++] = '.';
                out[k++] = digits[i];
            }
        }
        out[k] = '\0';
    } else {
        out[k++] = digits[0];
        if (n_digits > 1) {
            out[k++] = '.';
            for (int i = 1; i < n_digits; i++) out[k++] = digits[i];
        }
        snprintf(out + k, sizeof out - k, "e%c%02d", exponent < 0 ? '-' : '+', exponent < 0 ? -exponent : exponent);
    }
    snprintf(buf, size, "%s", out);
}

/* Whether Python's str.isprintable() is false for the code point u > 0x7f: the control,
 * format, separator and space characters (not Unicode's whole table: unassigned and private-use
 * code points print as they are here). */
static int unprintable(unsigned long u) {
    static const unsigned long ranges[][2] = {
        {0x80, 0xa0},       {0xad, 0xad},       {0x600, 0x605},     {0x61c, 0x61c},   {0x6dd, 0x6dd},
        {0x70f, 0x70f},     {0x890, 0x891},     {0x8e2, 0x8e2},     {0x1680, 0x1680}, {0x180e, 0x180e},
        {0x2000, 0x200f},   {0x2028, 0x202f},   {0x205f, 0x206f},   {0x3000, 0x3000}, {0xd800, 0xdfff},
        {0xfeff, 0xfeff},   {0xfff9, 0xfffb},   {0x110bd, 0x110bd}, {0x110cd, 0x110cd}, {0x13430, 0x13438},
        {0x1bca0, 0x1bca3}, {0x1d173, 0x1d17a}, {0xe0001, 0xe0001}, {0xe0020, 0xe007f},
    };
    for (size_t i = 0; i < sizeof ranges / sizeof ranges[0]; i++)
        if (u >= ranges[i][0] && u <= ranges[i][1]) return 1;
    return 0;
}

void fmu_repr_str(const char *s, char *buf, size_t size) {
    if (size == 0) return;
    char quote = (strchr(s, '\'') && !strchr(s, '"')) ? '"' : '\'';
    size_t k = 0;
#define PUT(ch)                            \
    do {                                   \
        if (k + 1 < size) buf[k++] = (ch); \
    } while (0)
    PUT(quote);
    for (const unsigned char *c = (const unsigned char *)s; *c; c++) {
        if (*c == '\\' || *c == (unsigned char)quote) {
            PUT('\\');
            PUT((char)*c);
        } else if (*c == '\n' || *c == '\r' || *c == '\t') {
            PUT('\\');
            PUT(*c == '\n' ? 'n' : *c == '\r' ? 'r' : 't');
        } else if (*c < 0x20 || *c == 0x7f) {
            char hex[5];
            snprintf(hex, sizeof hex, "\\x%02x", *c);
            for (int i = 0; hex[i]; i++) PUT(hex[i]);
        } else if (*c < 0x80) {
            PUT((char)*c);
        } else { /* a UTF-8 sequence: the character, or its escape where Python escapes it */
            const int len = *c >= 0xf0 ? 4 : *c >= 0xe0 ? 3 : *c >= 0xc0 ? 2 : 1;
            unsigned long u = len == 4 ? *c & 0x07u : len == 3 ? *c & 0x0fu : *c & 0x1fu;
            int valid = len > 1;
            for (int i = 1; i < len && valid; i++) {
                valid = (c[i] & 0xc0) == 0x80;
                u = (u << 6) | (c[i] & 0x3fu);
            }
            if (valid && unprintable(u)) {
                char esc[24];
                if (u < 0x100) snprintf(esc, sizeof esc, "\\x%02lx", u);
                else if (u < 0x10000) snprintf(esc, sizeof esc, "\\u%04lx", u);
                else snprintf(esc, sizeof esc, "\\U%08lx", u);
                for (int i = 0; esc[i]; i++) PUT(esc[i]);
            } else {
                for (int i = 0; i < (valid ? len : 1); i++) PUT((char)c[i]);
            }
            if (valid) c += len - 1;
        }
    }
    PUT(quote);
#undef PUT
    buf[k] = '\0';
}

/* --- finding variables ------------------------------------------------------------------------- */
static const VariableInfo *require(Instance *inst, const char *name, VarType type) {
    const VariableInfo *v = find_variable(name);
    if (!v) {
        fmu_log_error(inst, "%s: the model needs the variable '%s', which modelDescription.xml lacks", inst->name, name);
        return NULL;
    }
    if (v->type != type) {
        fmu_log_error(inst, "%s: the variable '%s' has another type in modelDescription.xml", inst->name, name);
        return NULL;
    }
    return v;
}

/* The first value reference of name[1..n] (n == 0: the scalar `name`), the references consecutive. */
static fmi2ValueReference array_ref(Instance *inst, const char *name, int n, VarType type) {
    if (n == 0) {
        const VariableInfo *v = require(inst, name, type);
        return v ? v->vr : NO_REF;
    }
    fmi2ValueReference first = NO_REF;
    char element[256];
    for (int i = 0; i < n; i++) {
        snprintf(element, sizeof element, "%s[%d]", name, i + 1);
        const VariableInfo *v = require(inst, element, type);
        if (!v) return NO_REF;
        if (i == 0) first = v->vr;
        else if (v->vr != first + (fmi2ValueReference)i) {
            fmu_log_error(inst, "%s: the value references of %s[1..%d] are not consecutive", inst->name, name, n);
            return NO_REF;
        }
    }
    return first;
}

double *fmu_real(Instance *inst, const char *name, int n) {
    fmi2ValueReference vr = array_ref(inst, name, n, VAR_REAL);
    return vr == NO_REF ? NULL : &inst->real[vr];
}

int *fmu_integer(Instance *inst, const char *name) {
    fmi2ValueReference vr = array_ref(inst, name, 0, VAR_INTEGER);
    return vr == NO_REF ? NULL : &inst->integer[vr];
}

int *fmu_boolean(Instance *inst, const char *name) {
    fmi2ValueReference vr = array_ref(inst, name, 0, VAR_BOOLEAN);
    return vr == NO_REF ? NULL : &inst->boolean[vr];
}

fmi2ValueReference fmu_string_ref(Instance *inst, const char *name) { return array_ref(inst, name, 0, VAR_STRING); }

const char *fmu_string_value(const Instance *inst, fmi2ValueReference vr) {
    return vr < inst->n_refs && inst->string[vr] ? inst->string[vr] : "";
}

int fmu_add_signal(Instance *inst, const char *value, const char *rate, const char *rate2, int n) {
    InstanceData *d = (InstanceData *)inst;
    if (inst->n_signals >= FMU_MAX_SIGNALS) {
        fmu_log_error(inst, "%s: more than %d input signals", inst->name, FMU_MAX_SIGNALS);
        return -1;
    }
    Signal *s = &inst->signals[inst->n_signals];
    s->n = n;
    s->value_vr = array_ref(inst, value, n, VAR_REAL);
    s->rate_vr = array_ref(inst, rate, n, VAR_REAL);
    s->rate2_vr = rate2 ? array_ref(inst, rate2, n, VAR_REAL) : NO_REF;
    if (s->value_vr == NO_REF || s->rate_vr == NO_REF || (rate2 && s->rate2_vr == NO_REF)) return -1;
    s->value = &inst->real[s->value_vr];
    s->rate = &inst->real[s->rate_vr];
    s->rate2 = rate2 ? &inst->real[s->rate2_vr] : NULL;
    s->times = calloc((size_t)n, sizeof(double));
    if (!s->times) return -1;
    s->required_value = s->required_rate = NULL;
    s->wiring_done = 0;
    s->wiring_start = NULL;
    s->current_t = NAN;
    for (int i = 0; i < n; i++) {
        s->times[i] = inst->t;
        d->slot[s->value_vr + i] = (SignalSlot){(signed char)inst->n_signals, ROLE_VALUE, i};
        d->slot[s->rate_vr + i] = (SignalSlot){(signed char)inst->n_signals, ROLE_RATE, i};
        if (rate2) d->slot[s->rate2_vr + i] = (SignalSlot){(signed char)inst->n_signals, ROLE_RATE, i};
    }
    return inst->n_signals++;
}

int fmu_mark_rate_outputs(Instance *inst, const char *name, int n) {
    fmi2ValueReference vr = array_ref(inst, name, n, VAR_REAL);
    if (vr == NO_REF) return -1;
    for (int i = 0; i < (n ? n : 1); i++) inst->is_rate_output[vr + (fmi2ValueReference)i] = 1;
    return 0;
}

/* --- input signals ---------------------------------------------------------------------------- */
void fmu_require_rate(Instance *inst, int signal, const char *value, const char *rate) {
    if (signal < 0 || signal >= inst->n_signals) return;
    inst->signals[signal].required_value = value;
    inst->signals[signal].required_rate = rate;
}

static int any_nonzero(const double *x, int n) {
    for (int i = 0; x && i < n; i++)
        if (x[i] != 0.0) return 1;
    return 0;
}

void fmu_check_wiring(Instance *inst, double t, double h) {
    if (h > FMU_STABLE_STEP_S * (1 + 1e-9) && !inst->step_warned) {
        inst->step_warned = 1;
        fmu_log(inst, fmi2Warning,
                "%s: communication step %g ms: the coupled system is measured stable only up to 1 ms in a generic "
                "(Jacobi) master, which loses the vehicle at 2 ms, and up to 2 ms in maglev's own Gauss-Seidel master "
                "(docs/interface.md, Measured)",
                inst->name, h * 1e3);
    }
    for (int k = 0; k < inst->n_signals; k++) {
        Signal *s = &inst->signals[k];
        if (!s->required_value || s->wiring_done) continue;
        double *u = malloc((size_t)s->n * sizeof(double));
        if (!u) return;
        fmu_effective_input(inst, k, u);
        if (!s->wiring_start) { /* the first check: these are the values to move from */
            s->wiring_start = u;
            u = malloc((size_t)s->n * sizeof(double));
            if (!u) return;
            memcpy(u, s->wiring_start, (size_t)s->n * sizeof(double));
        }
        int moved = 0;
        for (int i = 0; i < s->n; i++) moved |= u[i] != s->wiring_start[i];
        free(u);
        if (any_nonzero(s->rate, s->n) || any_nonzero(s->rate2, s->n)) {
            s->wiring_done = 1; /* connected */
        } else if (moved) {
            s->wiring_done = 1;
            fmu_log(inst, fmi2Warning,
                    "t = %.6f s: %s: the input %s moves while its rate %s stays 0: connect %s (docs/interface.md, "
                    "Which connections are required)",
                    t, inst->name, s->required_value, s->required_rate, s->required_rate);
        }
    }
}

void fmu_effective_input(const Instance *inst, int signal, double *out) {
    const Signal *s = &inst->signals[signal];
    const double t = inst->t, h = inst->step_hint;
    for (int i = 0; i < s->n; i++) {
        double elapsed = t - s->times[i];
        if (elapsed == 0.0) out[i] = s->value[i]; /* as set: the stored value itself */
        else if (!s->rate2) out[i] = s->value[i] + s->rate[i] * elapsed;
        else out[i] = s->value[i] + s->rate[i] * fmin(elapsed, h) + s->rate2[i] * fmax(elapsed - h, 0.0);
    }
}

void fmu_effective_rate(const Instance *inst, int signal, double *out) {
    const Signal *s = &inst->signals[signal];
    for (int i = 0; i < s->n; i++) {
        double elapsed = inst->t - s->times[i];
        out[i] = (s->rate2 && elapsed > 0.5 * inst->step_hint) ? s->rate2[i] : s->rate[i];
    }
}

int fmu_signal_is_current(const Instance *inst, int signal) {
    const Signal *s = &inst->signals[signal];
    for (int i = 0; i < s->n; i++)
        if (s->times[i] != inst->t) return 0;
    return 1;
}

int fmu_inputs_are_current(const Instance *inst) {
    for (int k = 0; k < inst->n_signals; k++)
        if (!fmu_signal_is_current(inst, k)) return 0;
    return 1;
}

/* MaglevSlave._rebase: fold the extrapolation since the values were set into the values. */
static void rebase(Instance *inst, int signal) {
    Signal *s = &inst->signals[signal];
    double now[256];
    double *buf = s->n <= 256 ? now : malloc((size_t)s->n * sizeof(double));
    if (!buf) return;
    fmu_effective_input(inst, signal, buf);
    for (int i = 0; i < s->n; i++) {
        s->value[i] = buf[i];
        s->times[i] = inst->t;
    }
    s->current_t = inst->t;
    if (buf != now) free(buf);
}

static int same_bits(double a, double b) { return memcmp(&a, &b, sizeof a) == 0; }

/* MaglevSlave._store_inputs for one element: 1 if the signal changed. */
static int store_input(Instance *inst, fmi2ValueReference vr, double value) {
    InstanceData *d = (InstanceData *)inst;
    SignalSlot slot = d->slot[vr];
    if (slot.signal < 0) {
        if (same_bits(inst->real[vr], value)) return 0;
        inst->real[vr] = value;
        return 1;
    }
    Signal *s = &inst->signals[(int)slot.signal];
    if (slot.role == ROLE_RATE) { /* a rate: keep the line so far, then the new slope */
        if (!(s->current_t == inst->t)) { /* the scan once per time, not once per rate set */
            if (!fmu_signal_is_current(inst, slot.signal)) rebase(inst, slot.signal);
            s->current_t = inst->t; /* store_input below keeps it: it sets times to inst->t only */
        }
        if (same_bits(inst->real[vr], value)) return 0;
        inst->real[vr] = value;
        return 1;
    }
    if (s->times[slot.index] == inst->t && same_bits(inst->real[vr], value)) return 0;
    inst->real[vr] = value;
    s->times[slot.index] = inst->t;
    return 1;
}

/* The value of rate_outputs as the Python layer reads it: stripped and lower-cased, into lower. */
static void rate_outputs_kind(const Instance *inst, char *lower, size_t size) {
    const InstanceData *d = (const InstanceData *)inst;
    const char *text = fmu_string_value(inst, d->rate_outputs);
    while (isspace((unsigned char)*text)) text++;
    size_t n = strlen(text);
    while (n && isspace((unsigned char)text[n - 1])) n--;
    if (n >= size) n = size - 1;
    for (size_t i = 0; i < n; i++) lower[i] = (char)tolower((unsigned char)text[i]);
    lower[n] = '\0';
}

int fmu_secant_rates(const Instance *inst) {
    const InstanceData *d = (const InstanceData *)inst;
    if (d->rate_outputs == NO_REF) return 1;
    char kind[256];
    rate_outputs_kind(inst, kind, sizeof kind);
    if (strcmp(kind, "secant") == 0) return 1;
    if (strcmp(kind, "derivative") == 0) return 0;
    return -1;
}

int fmu_resource_path(const Instance *inst, const char *relative, char *buf, size_t size) {
    if (!inst->resources) return 0;
    int n = snprintf(buf, size, "%s/%s", inst->resources, relative);
    return n > 0 && (size_t)n < size;
}

int fmu_substeps(double step_s, double max_substep_s) {
    double n = ceil(step_s / max_substep_s - 1e-9);
    return n < 1.0 ? 1 : (int)n;
}

/* --- setting values from text (start values) ----------------------------------------------------- */
static int set_string(Instance *inst, fmi2ValueReference vr, const char *text) {
    char *copy = copy_text(text);
    if (!copy) return 0;
    free(inst->string[vr]);
    inst->string[vr] = copy;
    return 1;
}

static int set_from_text(Instance *inst, const VariableInfo *v, const char *text) {
    switch (v->type) {
    case VAR_REAL: inst->real[v->vr] = strtod(text, NULL); return 1;
    case VAR_INTEGER: inst->integer[v->vr] = (int)strtol(text, NULL, 10); return 1;
    case VAR_BOOLEAN: inst->boolean[v->vr] = strcmp(text, "true") == 0 || strcmp(text, "1") == 0; return 1;
    case VAR_STRING: return set_string(inst, v->vr, text);
    }
    return 0;
}

/* resources/start_values.json, the flat object {"name": value} that maglev export-ssp writes:
 * the scenario's parameter values as this FMU's defaults (MaglevSlave.load_start_values). */
typedef struct {
    const char *p;
    int ok;
} Json;

static void json_space(Json *j) {
    while (*j->p && isspace((unsigned char)*j->p)) j->p++;
}

static int json_string(Json *j, char *out, size_t size) {
    size_t k = 0;
    if (*j->p != '"') return 0;
    j->p++;
    while (*j->p && *j->p != '"') {
        char c = *j->p++;
        if (c == '\\') {
            char e = *j->p++;
            c = e == 'n' ? '\n' : e == 't' ? '\t' : e == 'r' ? '\r' : e == 'b' ? '\b' : e == 'f' ? '\f' : e;
            if (e == 'u') { /* \uXXXX: ASCII only (file paths and names) */
                char hex[5] = {0};
                for (int i = 0; i < 4 && *j->p; i++) hex[i] = *j->p++;
                c = (char)strtol(hex, NULL, 16);
            }
        }
        if (k + 1 >= size) return 0;
        out[k++] = c;
    }
    if (*j->p != '"') return 0;
    j->p++;
    out[k] = '\0';
    return 1;
}

static int apply_start_values(Instance *inst) {
    char path[4096];
    if (!fmu_resource_path(inst, START_VALUES_FILE, path, sizeof path)) return 1;
    FILE *f = fopen(path, "rb");
    if (!f) return 1; /* none shipped: the XML start values stand */
    fseek(f, 0, SEEK_END);
    long size = ftell(f);
    fseek(f, 0, SEEK_SET);
    char *text = size >= 0 ? malloc((size_t)size + 1) : NULL;
    if (!text || fread(text, 1, (size_t)size, f) != (size_t)size) {
        fclose(f);
        free(text);
        fmu_log_error(inst, "%s: cannot read %s", inst->name, path);
        return 0;
    }
    fclose(f);
    text[size] = '\0';
    Json j = {text, 1};
    char name[512], value[4096];
    int ok = 1;
    json_space(&j);
    if (*j.p++ != '{') ok = 0;
    for (json_space(&j); ok && *j.p && *j.p != '}'; json_space(&j)) {
        if (!json_string(&j, name, sizeof name)) { ok = 0; break; }
        json_space(&j);
        if (*j.p++ != ':') { ok = 0; break; }
        json_space(&j);
        const VariableInfo *v = find_variable(name);
        if (!v || v->causality != CAUSALITY_PARAMETER) {
            fmu_log_error(inst, "%s: %s: no such parameter '%s'", inst->name, START_VALUES_FILE, name);
            free(text);
            return 0;
        }
        if (*j.p == '"') {
            if (!json_string(&j, value, sizeof value)) { ok = 0; break; }
        } else {
            size_t k = 0;
            while (*j.p && *j.p != ',' && *j.p != '}' && !isspace((unsigned char)*j.p) && k + 1 < sizeof value) value[k++] = *j.p++;
            value[k] = '\0';
        }
        if (v->type == VAR_INTEGER || v->type == VAR_BOOLEAN) { /* JSON true/false and numbers like 30.0 */
            int as_int = strcmp(value, "true") == 0 ? 1 : strcmp(value, "false") == 0 ? 0 : (int)strtod(value, NULL);
            if (v->type == VAR_INTEGER) inst->integer[v->vr] = as_int;
            else inst->boolean[v->vr] = as_int != 0;
        } else if (!set_from_text(inst, v, value)) ok = 0;
        json_space(&j);
        if (*j.p == ',') j.p++;
    }
    free(text);
    if (!ok) fmu_log_error(inst, "%s: %s is not a flat JSON object of parameter values", inst->name, START_VALUES_FILE);
    return ok;
}

/* --- the resources folder from its URI ------------------------------------------------------------ */
static char *resources_path(const char *uri) {
    if (!uri || !*uri) return NULL;
    const char *p = uri;
    if (strncmp(p, "file://", 7) == 0) {
        p += 7;
        if (*p != '/') p = strchr(p, '/') ? strchr(p, '/') : p; /* file://host/path */
    } else if (strncmp(p, "file:", 5) == 0) {
        p += 5;
    }
    /* file:///C:/dir on Windows: drop the slash before the drive letter */
    if (p[0] == '/' && isalpha((unsigned char)p[1]) && p[2] == ':') p++;
    char *out = malloc(strlen(p) + 1);
    if (!out) return NULL;
    size_t k = 0;
    for (; *p; p++) {
        if (*p == '%' && isxdigit((unsigned char)p[1]) && isxdigit((unsigned char)p[2])) {
            char hex[3] = {p[1], p[2], 0};
            out[k++] = (char)strtol(hex, NULL, 16);
            p += 2;
        } else {
            out[k++] = *p;
        }
    }
    while (k > 1 && (out[k - 1] == '/' || out[k - 1] == '\\')) k--;
    out[k] = '\0';
    return out;
}

/* --- instance life --------------------------------------------------------------------------------- */
static void free_signals(Instance *inst) {
    for (int k = 0; k < inst->n_signals; k++) {
        free(inst->signals[k].times);
        free(inst->signals[k].wiring_start);
    }
    inst->n_signals = 0;
}

static void free_instance(Instance *inst) {
    if (!inst) return;
    InstanceData *d = (InstanceData *)inst;
    if (d->model_ready) model_free(inst, inst->model);
    free_signals(inst);
    if (inst->string)
        for (size_t i = 0; i < inst->n_refs; i++) free(inst->string[i]);
    free(inst->string);
    free(inst->real);
    free(inst->integer);
    free(inst->boolean);
    free(inst->kind);
    free(inst->is_rate_output);
    free(d->slot);
    free(inst->resources);
    free(inst->name);
    free(inst);
}

/* Variables at their start values, then the model, then start_values.json (fmi2Instantiate, fmi2Reset). */
static int start_instance(Instance *inst) {
    InstanceData *d = (InstanceData *)inst;
    inst->t0 = inst->t = 0.0;
    inst->step_hint = DEFAULT_STEP_S;
    for (size_t i = 0; i < N_MODEL_VARIABLES; i++) {
        const VariableInfo *v = &MODEL_VARIABLES[i];
        if (v->start && !set_from_text(inst, v, v->start)) return 0;
        if (v->type == VAR_STRING && !inst->string[v->vr] && !set_string(inst, v->vr, "")) return 0;
    }
    for (size_t vr = 0; vr < inst->n_refs; vr++) d->slot[vr] = (SignalSlot){-1, ROLE_NONE, 0};
    const VariableInfo *rate_outputs = find_variable("rate_outputs");
    d->rate_outputs = rate_outputs && rate_outputs->type == VAR_STRING ? rate_outputs->vr : NO_REF;
    inst->model = model_create(inst);
    if (!inst->model) return 0;
    d->model_ready = 1;
    if (!apply_start_values(inst)) return 0;
    model_parameters_changed(inst, inst->model);
    inst->state = STATE_INSTANTIATED;
    return 1;
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    (void)visible;
    InstanceData *d = calloc(1, sizeof *d);
    if (!d) return NULL;
    Instance *inst = &d->pub;
    inst->name = copy_text(instanceName ? instanceName : MODEL_IDENTIFIER);
    if (functions) memcpy((void *)&inst->callbacks, functions, sizeof *functions);
    inst->logging_on = loggingOn;
    if (fmuType != fmi2CoSimulation) {
        fmu_log_error(inst, "%s: %s is a co-simulation FMU only", inst->name, MODEL_IDENTIFIER);
        free_instance(inst);
        return NULL;
    }
    if (!fmuGUID || strcmp(fmuGUID, MODEL_GUID) != 0) {
        fmu_log_error(inst, "%s: GUID %s is not this binary's %s (modelDescription.xml and binary of other builds)",
                      inst->name, fmuGUID ? fmuGUID : "(null)", MODEL_GUID);
        free_instance(inst);
        return NULL;
    }
    inst->resources = resources_path(fmuResourceLocation);
    fmi2ValueReference largest = 0;
    for (size_t i = 0; i < N_MODEL_VARIABLES; i++)
        if (MODEL_VARIABLES[i].vr > largest) largest = MODEL_VARIABLES[i].vr;
    inst->n_refs = (size_t)largest + 1;
    inst->real = calloc(inst->n_refs, sizeof(double));
    inst->integer = calloc(inst->n_refs, sizeof(int));
    inst->boolean = calloc(inst->n_refs, sizeof(int));
    inst->string = calloc(inst->n_refs, sizeof(char *));
    inst->kind = calloc(inst->n_refs, 1);
    inst->is_rate_output = calloc(inst->n_refs, 1);
    d->slot = calloc(inst->n_refs, sizeof(SignalSlot));
    if (!inst->name || !inst->real || !inst->integer || !inst->boolean || !inst->string || !inst->kind ||
        !inst->is_rate_output || !d->slot) {
        free_instance(inst);
        return NULL;
    }
    for (size_t i = 0; i < N_MODEL_VARIABLES; i++) inst->kind[MODEL_VARIABLES[i].vr] = (unsigned char)(1 + MODEL_VARIABLES[i].causality);
    if (!start_instance(inst)) {
        fmu_log_error(inst, "%s: fmi2Instantiate failed (see the messages before)", inst->name);
        free_instance(inst);
        return NULL;
    }
    return inst;
}

void fmi2FreeInstance(fmi2Component c) { free_instance((Instance *)c); }

fmi2Status fmi2Reset(fmi2Component c) {
    Instance *inst = (Instance *)c;
    InstanceData *d = (InstanceData *)inst;
    if (d->model_ready) model_free(inst, inst->model);
    d->model_ready = 0;
    inst->model = NULL;
    free_signals(inst);
    memset(inst->real, 0, inst->n_refs * sizeof(double));
    memset(inst->integer, 0, inst->n_refs * sizeof(int));
    memset(inst->boolean, 0, inst->n_refs * sizeof(int));
    memset(inst->is_rate_output, 0, inst->n_refs);
    if (!start_instance(inst)) {
        inst->state = STATE_ERROR;
        return fmi2Error;
    }
    return fmi2OK;
}

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[]) {
    (void)nCategories;
    (void)categories;
    ((Instance *)c)->logging_on = loggingOn;
    return fmi2OK;
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    (void)toleranceDefined;
    (void)tolerance;
    (void)stopTimeDefined;
    (void)stopTime;
    Instance *inst = (Instance *)c;
    inst->t0 = inst->t = startTime;
    for (int k = 0; k < inst->n_signals; k++) { /* inputs set before now count as set at the start */
        for (int i = 0; i < inst->signals[k].n; i++) inst->signals[k].times[i] = startTime;
        inst->signals[k].current_t = NAN;
    }
    model_inputs_changed(inst, inst->model, -1);
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    ((Instance *)c)->state = STATE_INITIALIZATION;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *inst = (Instance *)c;
    int problems = model_parameter_problems(inst, inst->model);
    InstanceData *d = (InstanceData *)inst;
    if (d->rate_outputs != NO_REF && fmu_secant_rates(inst) < 0) {
        char kind[256], quoted[4 * sizeof kind + 3]; /* repr: at most \xhh per byte, and quotes */
        rate_outputs_kind(inst, kind, sizeof kind);
        fmu_repr_str(kind, quoted, sizeof quoted);
        fmu_bad_parameter(inst, "rate_outputs = %s must be one of ['secant', 'derivative']", quoted);
        problems++;
    }
    if (problems) {
        inst->state = STATE_ERROR;
        return fmi2Error;
    }
    model_inputs_changed(inst, inst->model, -1);
    inst->state = STATE_STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    ((Instance *)c)->state = STATE_TERMINATED;
    return fmi2OK;
}

/* --- getting and setting values ------------------------------------------------------------------- */
static int check_refs(Instance *inst, const fmi2ValueReference vr[], size_t n, const char *function) {
    for (size_t i = 0; i < n; i++) {
        if (vr[i] >= inst->n_refs || !inst->kind[vr[i]]) {
            fmu_log_error(inst, "%s: %s: no variable has value reference %u", inst->name, function, (unsigned)vr[i]);
            return 0;
        }
    }
    return 1;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    if (!check_refs(inst, vr, nvr, "fmi2GetReal")) return fmi2Error;
    int outputs = 0, rates = 0;
    for (size_t i = 0; i < nvr; i++) {
        if (inst->kind[vr[i]] == 1 + CAUSALITY_OUTPUT) outputs = 1;
        if (inst->is_rate_output[vr[i]]) rates = 1;
    }
    if (outputs) {
        fmi2Status status = model_update_outputs(inst, inst->model, rates);
        if (status > fmi2Warning) return status;
    }
    for (size_t i = 0; i < nvr; i++) value[i] = inst->real[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    Instance *inst = (Instance *)c;
    InstanceData *d = (InstanceData *)inst;
    if (!check_refs(inst, vr, nvr, "fmi2SetReal")) return fmi2Error;
    unsigned changed = 0, parameters = 0; /* bit k: signal k; bit FMU_MAX_SIGNALS: an input of no signal */
    for (size_t i = 0; i < nvr; i++) {
        unsigned kind = inst->kind[vr[i]];
        if (kind == 1 + CAUSALITY_INPUT) {
            if (store_input(inst, vr[i], value[i])) {
                int s = d->slot[vr[i]].signal;
                changed |= 1u << (s < 0 ? FMU_MAX_SIGNALS : s);
            }
        } else if (kind == 1 + CAUSALITY_PARAMETER) {
            inst->real[vr[i]] = value[i];
            parameters = 1;
        } else {
            fmu_log_error(inst, "%s: fmi2SetReal: value reference %u is not an input or a parameter", inst->name, (unsigned)vr[i]);
            return fmi2Error;
        }
    }
    if (parameters) model_parameters_changed(inst, inst->model);
    for (int k = 0; k < inst->n_signals; k++)
        if (changed & (1u << k)) model_inputs_changed(inst, inst->model, k);
    if (changed & (1u << FMU_MAX_SIGNALS)) model_inputs_changed(inst, inst->model, -1);
    return fmi2OK;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    Instance *inst = (Instance *)c;
    if (!check_refs(inst, vr, nvr, "fmi2GetInteger")) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) value[i] = inst->integer[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    Instance *inst = (Instance *)c;
    if (!check_refs(inst, vr, nvr, "fmi2GetBoolean")) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) value[i] = inst->boolean[vr[i]];
    return fmi2OK;
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    Instance *inst = (Instance *)c;
    if (!check_refs(inst, vr, nvr, "fmi2GetString")) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) value[i] = fmu_string_value(inst, vr[i]);
    return fmi2OK;
}

static fmi2Status set_parameters(Instance *inst, const fmi2ValueReference vr[], size_t nvr, const char *function) {
    if (!check_refs(inst, vr, nvr, function)) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (inst->kind[vr[i]] != 1 + CAUSALITY_PARAMETER) {
            fmu_log_error(inst, "%s: %s: value reference %u is not a parameter", inst->name, function, (unsigned)vr[i]);
            return fmi2Error;
        }
    }
    return fmi2OK;
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    Instance *inst = (Instance *)c;
    if (set_parameters(inst, vr, nvr, "fmi2SetInteger") != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) inst->integer[vr[i]] = value[i];
    if (nvr) model_parameters_changed(inst, inst->model);
    return fmi2OK;
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    Instance *inst = (Instance *)c;
    if (set_parameters(inst, vr, nvr, "fmi2SetBoolean") != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) inst->boolean[vr[i]] = value[i] != fmi2False;
    if (nvr) model_parameters_changed(inst, inst->model);
    return fmi2OK;
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    Instance *inst = (Instance *)c;
    if (set_parameters(inst, vr, nvr, "fmi2SetString") != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; i++)
        if (!set_string(inst, vr[i], value[i])) return fmi2Error;
    if (nvr) model_parameters_changed(inst, inst->model);
    return fmi2OK;
}

/* --- stepping --------------------------------------------------------------------------------------- */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    (void)noSetFMUStatePriorToCurrentPoint;
    Instance *inst = (Instance *)c;
    if (inst->state != STATE_STEP) {
        fmu_log_error(inst, "%s: fmi2DoStep is allowed only after fmi2ExitInitializationMode succeeded", inst->name);
        return fmi2Error;
    }
    if (!(communicationStepSize > 0.0) || !isfinite(currentCommunicationPoint)) {
        fmu_log_error(inst, "%s: fmi2DoStep(%g, %g): the step must be > 0 s from a finite time", inst->name,
                      currentCommunicationPoint, communicationStepSize);
        return fmi2Error;
    }
    return model_do_step(inst, inst->model, currentCommunicationPoint, communicationStepSize);
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    fmu_log_error((Instance *)c, "%s: fmi2CancelStep: doStep never runs asynchronously", ((Instance *)c)->name);
    return fmi2Error;
}

static fmi2Status no_status(fmi2Component c, const char *function) {
    fmu_log((Instance *)c, fmi2Discard, "%s: %s: no such status (doStep never runs asynchronously)", ((Instance *)c)->name,
            function);
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetStatus");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    Instance *inst = (Instance *)c;
    if (s == fmi2LastSuccessfulTime) {
        *value = inst->t;
        return fmi2OK;
    }
    return no_status(c, "fmi2GetRealStatus");
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetIntegerStatus");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    if (s == fmi2Terminated) {
        *value = fmi2False;
        return fmi2OK;
    }
    return no_status(c, "fmi2GetBooleanStatus");
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    (void)s;
    (void)value;
    return no_status(c, "fmi2GetStringStatus");
}

static fmi2Status unsupported(fmi2Component c, const char *function) {
    fmu_log_error((Instance *)c, "%s: %s is not supported by this FMU (see its modelDescription.xml)", ((Instance *)c)->name,
                  function);
    return fmi2Error;
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2SetRealInputDerivatives");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return unsupported(c, "fmi2GetRealOutputDerivatives");
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return unsupported(c, "fmi2GetDirectionalDerivative");
}

/* --- FMU states: rollback and serialisation ----------------------------------------------------------- */
static size_t signal_time_count(const Instance *inst) {
    size_t n = 0;
    for (int k = 0; k < inst->n_signals; k++) n += (size_t)inst->signals[k].n;
    return n;
}

static void free_snapshot(Snapshot *s) {
    if (!s) return;
    if (s->string)
        for (size_t i = 0; i < s->n_refs; i++) free(s->string[i]);
    free(s->string);
    free(s->real);
    free(s->integer);
    free(s->boolean);
    free(s->signal_times);
    free(s->model);
    free(s);
}

static Snapshot *new_snapshot(size_t n_refs, size_t n_times, size_t n_model) {
    Snapshot *s = calloc(1, sizeof *s);
    if (!s) return NULL;
    s->n_refs = n_refs;
    s->n_model = n_model;
    s->real = calloc(n_refs, sizeof(double));
    s->integer = calloc(n_refs, sizeof(int));
    s->boolean = calloc(n_refs, sizeof(int));
    s->string = calloc(n_refs, sizeof(char *));
    s->signal_times = calloc(n_times ? n_times : 1, sizeof(double));
    s->model = calloc(n_model ? n_model : 1, sizeof(double));
    if (!s->real || !s->integer || !s->boolean || !s->string || !s->signal_times || !s->model) {
        free_snapshot(s);
        return NULL;
    }
    return s;
}

static fmi2Status take_snapshot(Instance *inst, Snapshot **out) {
    size_t n_model = model_state_size(inst, inst->model);
    Snapshot *s = *out;
    if (!s || s->n_model != n_model) {
        free_snapshot(s);
        *out = s = new_snapshot(inst->n_refs, signal_time_count(inst), n_model);
        if (!s) return fmi2Error;
    }
    s->t0 = inst->t0;
    s->t = inst->t;
    s->step_hint = inst->step_hint;
    memcpy(s->real, inst->real, inst->n_refs * sizeof(double));
    memcpy(s->integer, inst->integer, inst->n_refs * sizeof(int));
    memcpy(s->boolean, inst->boolean, inst->n_refs * sizeof(int));
    for (size_t i = 0; i < inst->n_refs; i++) {
        if (!inst->string[i]) continue;
        free(s->string[i]);
        if (!(s->string[i] = copy_text(inst->string[i]))) return fmi2Error;
    }
    size_t k = 0;
    for (int g = 0; g < inst->n_signals; g++)
        for (int i = 0; i < inst->signals[g].n; i++) s->signal_times[k++] = inst->signals[g].times[i];
    model_state_save(inst, inst->model, s->model);
    return fmi2OK;
}

static int same_parameters(const Instance *inst, const Snapshot *s) {
    for (size_t i = 0; i < N_MODEL_VARIABLES; i++) {
        const VariableInfo *v = &MODEL_VARIABLES[i];
        if (v->causality != CAUSALITY_PARAMETER) continue;
        fmi2ValueReference r = v->vr;
        if ((v->type == VAR_REAL && !same_bits(inst->real[r], s->real[r])) ||
            (v->type == VAR_INTEGER && inst->integer[r] != s->integer[r]) ||
            (v->type == VAR_BOOLEAN && inst->boolean[r] != s->boolean[r]) ||
            (v->type == VAR_STRING && strcmp(fmu_string_value(inst, r), s->string[r] ? s->string[r] : "") != 0))
            return 0;
    }
    return 1;
}

static fmi2Status restore_snapshot(Instance *inst, const Snapshot *s) {
    if (s->n_refs != inst->n_refs || (s->n_model && !s->model)) return fmi2Error;
    int parameters = !same_parameters(inst, s);
    inst->t0 = s->t0;
    inst->t = s->t;
    inst->step_hint = s->step_hint;
    memcpy(inst->real, s->real, inst->n_refs * sizeof(double));
    memcpy(inst->integer, s->integer, inst->n_refs * sizeof(int));
    memcpy(inst->boolean, s->boolean, inst->n_refs * sizeof(int));
    for (size_t i = 0; i < inst->n_refs; i++)
        if (s->string[i] && !set_string(inst, (fmi2ValueReference)i, s->string[i])) return fmi2Error;
    size_t k = 0;
    for (int g = 0; g < inst->n_signals; g++) {
        for (int i = 0; i < inst->signals[g].n; i++) inst->signals[g].times[i] = s->signal_times[k++];
        inst->signals[g].current_t = NAN;
    }
    if (parameters) model_parameters_changed(inst, inst->model);
    return model_state_restore(inst, inst->model, s->model, s->n_model);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state) {
    Instance *inst = (Instance *)c;
    Snapshot *s = (Snapshot *)*state;
    fmi2Status status = take_snapshot(inst, &s);
    *state = s;
    if (status != fmi2OK) fmu_log_error(inst, "%s: fmi2GetFMUstate: out of memory", inst->name);
    return status;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state) {
    Instance *inst = (Instance *)c;
    if (!state) {
        fmu_log_error(inst, "%s: fmi2SetFMUstate: no state given", inst->name);
        return fmi2Error;
    }
    fmi2Status status = restore_snapshot(inst, (const Snapshot *)state);
    if (status != fmi2OK) fmu_log_error(inst, "%s: fmi2SetFMUstate: the state does not fit this instance", inst->name);
    return status;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state) {
    (void)c;
    if (state) {
        free_snapshot((Snapshot *)*state);
        *state = NULL;
    }
    return fmi2OK;
}

/* Serialised form: magic, version, GUID, then sizes and the arrays, in this platform's byte order. */
typedef struct {
    char *p;
    const char *end;
    int ok;
} Cursor;

static void put(Cursor *w, const void *data, size_t n) {
    if (!w->ok || (size_t)(w->end - w->p) < n) {
        w->ok = 0;
        return;
    }
    memcpy(w->p, data, n);
    w->p += n;
}

static void get(Cursor *r, void *data, size_t n) {
    if (!r->ok || (size_t)(r->end - r->p) < n) {
        r->ok = 0;
        return;
    }
    memcpy(data, r->p, n);
    r->p += n;
}

static size_t strings_size(const Snapshot *s) {
    size_t n = 0;
    for (size_t i = 0; i < s->n_refs; i++) n += sizeof(size_t) + (s->string[i] ? strlen(s->string[i]) : 0);
    return n;
}

static size_t serialized_size(const Instance *inst, const Snapshot *s) {
    return 8 + sizeof(int) + sizeof MODEL_GUID + 3 * sizeof(size_t) + 3 * sizeof(double) +
           s->n_refs * (sizeof(double) + 2 * sizeof(int)) + strings_size(s) + signal_time_count(inst) * sizeof(double) +
           s->n_model * sizeof(double);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size) {
    if (!state) return fmi2Error;
    *size = serialized_size((Instance *)c, (const Snapshot *)state);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte data[], size_t size) {
    Instance *inst = (Instance *)c;
    const Snapshot *s = (const Snapshot *)state;
    if (!s) return fmi2Error;
    Cursor w = {data, data + size, 1};
    int version = STATE_VERSION;
    size_t n_times = signal_time_count(inst);
    put(&w, STATE_MAGIC, 8);
    put(&w, &version, sizeof version);
    put(&w, MODEL_GUID, sizeof MODEL_GUID);
    put(&w, &s->n_refs, sizeof(size_t));
    put(&w, &n_times, sizeof(size_t));
    put(&w, &s->n_model, sizeof(size_t));
    put(&w, &s->t0, sizeof(double));
    put(&w, &s->t, sizeof(double));
    put(&w, &s->step_hint, sizeof(double));
    put(&w, s->real, s->n_refs * sizeof(double));
    put(&w, s->integer, s->n_refs * sizeof(int));
    put(&w, s->boolean, s->n_refs * sizeof(int));
    for (size_t i = 0; i < s->n_refs; i++) {
        size_t n = s->string[i] ? strlen(s->string[i]) : 0;
        put(&w, &n, sizeof n);
        if (n) put(&w, s->string[i], n);
    }
    put(&w, s->signal_times, n_times * sizeof(double));
    put(&w, s->model, s->n_model * sizeof(double));
    if (!w.ok) {
        fmu_log_error(inst, "%s: fmi2SerializeFMUstate: %zu bytes are too few", inst->name, size);
        return fmi2Error;
    }
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *state) {
    Instance *inst = (Instance *)c;
    Cursor r = {(char *)serializedState, serializedState + size, 1};
    char magic[8], guid[sizeof MODEL_GUID];
    int version = 0;
    size_t n_refs = 0, n_times = 0, n_model = 0;
    get(&r, magic, 8);
    get(&r, &version, sizeof version);
    get(&r, guid, sizeof guid);
    get(&r, &n_refs, sizeof n_refs);
    get(&r, &n_times, sizeof n_times);
    get(&r, &n_model, sizeof n_model);
    if (!r.ok || memcmp(magic, STATE_MAGIC, 8) != 0 || version != STATE_VERSION || memcmp(guid, MODEL_GUID, sizeof guid) != 0 ||
        n_refs != inst->n_refs || n_times != signal_time_count(inst) || n_model > size / sizeof(double)) {
        fmu_log_error(inst, "%s: fmi2DeSerializeFMUstate: not a serialised state of this FMU (%s)", inst->name, MODEL_GUID);
        return fmi2Error;
    }
    Snapshot *s = new_snapshot(n_refs, n_times, n_model);
    if (!s) return fmi2Error;
    get(&r, &s->t0, sizeof(double));
    get(&r, &s->t, sizeof(double));
    get(&r, &s->step_hint, sizeof(double));
    get(&r, s->real, n_refs * sizeof(double));
    get(&r, s->integer, n_refs * sizeof(int));
    get(&r, s->boolean, n_refs * sizeof(int));
    for (size_t i = 0; i < n_refs && r.ok; i++) {
        size_t n = 0;
        get(&r, &n, sizeof n);
        if (!r.ok || n > (size_t)(r.end - r.p)) {
            r.ok = 0;
            break;
        }
        if (n || (i < inst->n_refs && inst->string[i])) {
            s->string[i] = malloc(n + 1);
            if (!s->string[i]) {
                r.ok = 0;
                break;
            }
            get(&r, s->string[i], n);
            s->string[i][n] = '\0';
        }
    }
    get(&r, s->signal_times, n_times * sizeof(double));
    get(&r, s->model, n_model * sizeof(double));
    if (!r.ok) {
        free_snapshot(s);
        fmu_log_error(inst, "%s: fmi2DeSerializeFMUstate: the serialised state is truncated", inst->name);
        return fmi2Error;
    }
    free_snapshot((Snapshot *)*state);
    *state = s;
    return fmi2OK;
}
