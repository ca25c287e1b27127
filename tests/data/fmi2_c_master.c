/* A generic FMI 2.0 co-simulation master in C, as a C tool couples FMUs: load each FMU's binary
 * (dlopen on Linux, LoadLibrary on Windows), instantiate, connect outputs to inputs, and step
 * all FMUs with a fixed step, record, then exchange every connection (generic Jacobi: what
 * fmpy's SSP master and libcosim do, and our master's scheme "jacobi-plain"). Nothing of Python
 * anywhere: tests/test_native_fmus.py runs it with an empty environment (env -i), under valgrind
 * and AddressSanitizer, and its win64 build under wine with the FMUs' win64 binaries.
 *
 *   fmi2_c_master CONFIG OUT_CSV
 *
 * CONFIG, one item per line ('#' comments):
 *   fmu DIR MODEL_IDENTIFIER GUID       an unpacked FMU (index 0, 1, ... in order)
 *   real FMU VR VALUE                   a Real parameter set before initialisation
 *   connect SRC_FMU SRC_VR DST_FMU DST_VR
 *   record FMU VR LABEL                 a column of OUT_CSV
 *   steps N / step H                    N macro steps of H seconds
 *   states N                            every N steps, a step taken back first: per FMU
 *                                       fmi2GetFMUstate, serialise, deserialise (the copy is kept,
 *                                       the state freed); all step; per FMU fmi2SetFMUstate of the
 *                                       copy, free it; then the step as usual (the run must not change)
 *   cycles N                            instead of a run: N times instantiate, initialise, one step,
 *                                       free, per FMU (prints "resident_kib AT_10_PERCENT AT_END")
 * OUT_CSV gets "time,LABEL,..." and one row per communication point (%.17g): at t = 0 after the
 * initial exchange, then the outputs right after each step, before the exchange (as libcosim's
 * observer and fmpy's SSP master record them). At the end every FMU is terminated and freed and
 * its library unloaded. Exit 0 if every call returned fmi2OK or fmi2Warning, 1 (with the failing
 * call named) otherwise.
 */
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#ifdef _WIN32
#include <windows.h>
#define LIBRARY HMODULE
#define PLATFORM "win64"
#define SUFFIX ".dll"
static LIBRARY open_library(const char *path) {
    char native[8192];
    if (snprintf(native, sizeof native, "%s", path) >= (int)sizeof native) return NULL;
    for (char *p = native; *p; p++)
        if (*p == '/') *p = '\\';
    return LoadLibraryA(native);
}
static void *symbol(LIBRARY lib, const char *name) { return (void *)GetProcAddress(lib, name); }
static void close_library(LIBRARY lib) { FreeLibrary(lib); }
#else
#include <dlfcn.h>
#define LIBRARY void *
#define PLATFORM "linux64"
#define SUFFIX ".so"
static LIBRARY open_library(const char *path) { return dlopen(path, RTLD_NOW | RTLD_LOCAL); }
static void *symbol(LIBRARY lib, const char *name) { return dlsym(lib, name); }
static void close_library(LIBRARY lib) { dlclose(lib); }
#endif

#include "fmi2Functions.h"

#define MAX_FMUS 8
#define MAX_ITEMS 4096

typedef struct {
    char dir[2048], id[256], guid[256];
    LIBRARY lib;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2DoStepTYPE *do_step;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2TerminateTYPE *terminate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2GetFMUstateTYPE *get_state;
    fmi2SetFMUstateTYPE *set_state;
    fmi2FreeFMUstateTYPE *free_state;
    fmi2SerializedFMUstateSizeTYPE *state_size;
    fmi2SerializeFMUstateTYPE *serialize;
    fmi2DeSerializeFMUstateTYPE *deserialize;
} Fmu;

typedef struct {
    int src, dst;
    fmi2ValueReference src_vr, dst_vr;
} Link;

typedef struct {
    int fmu;
    fmi2ValueReference vr;
    double value;
    char label[64];
} Item;

static Fmu fmus[MAX_FMUS];
static int n_fmus;
static Link links[MAX_ITEMS];
static int n_links;
static Item params[MAX_ITEMS], records[MAX_ITEMS];
static int n_params, n_records;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    (void)env;
    char text[4096];
    va_list args;
    va_start(args, message);
    vsnprintf(text, sizeof text, message, args);
    va_end(args);
    fprintf(stderr, "[%s] status %d %s: %s\n", name ? name : "?", (int)status, category ? category : "", text);
}

static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

#define CHECK(call, what, f)                                                                  \
    do {                                                                                      \
        fmi2Status s_ = (call);                                                               \
        if (s_ > fmi2Warning) {                                                               \
            fprintf(stderr, "master: %s of %s returned status %d\n", what, (f)->id, (int)s_); \
            return 1;                                                                         \
        }                                                                                     \
    } while (0)

static void *need(Fmu *f, const char *name) {
    void *p = symbol(f->lib, name);
    if (!p) {
        fprintf(stderr, "master: %s not found in %s\n", name, f->id);
        exit(1);
    }
    return p;
}

static int load(Fmu *f) {
    char path[8192];
    if (snprintf(path, sizeof path, "%s/binaries/%s/%s%s", f->dir, PLATFORM, f->id, SUFFIX) >= (int)sizeof path) {
        fprintf(stderr, "master: the path of %s is too long\n", f->id);
        return 1;
    }
    f->lib = open_library(path);
    if (!f->lib) {
        fprintf(stderr, "master: cannot load %s\n", path);
        return 1;
    }
    f->instantiate = (fmi2InstantiateTYPE *)need(f, "fmi2Instantiate");
    f->setup = (fmi2SetupExperimentTYPE *)need(f, "fmi2SetupExperiment");
    f->enter = (fmi2EnterInitializationModeTYPE *)need(f, "fmi2EnterInitializationMode");
    f->exit_init = (fmi2ExitInitializationModeTYPE *)need(f, "fmi2ExitInitializationMode");
    f->do_step = (fmi2DoStepTYPE *)need(f, "fmi2DoStep");
    f->get_real = (fmi2GetRealTYPE *)need(f, "fmi2GetReal");
    f->set_real = (fmi2SetRealTYPE *)need(f, "fmi2SetReal");
    f->terminate = (fmi2TerminateTYPE *)need(f, "fmi2Terminate");
    f->free_instance = (fmi2FreeInstanceTYPE *)need(f, "fmi2FreeInstance");
    f->get_state = (fmi2GetFMUstateTYPE *)need(f, "fmi2GetFMUstate");
    f->set_state = (fmi2SetFMUstateTYPE *)need(f, "fmi2SetFMUstate");
    f->free_state = (fmi2FreeFMUstateTYPE *)need(f, "fmi2FreeFMUstate");
    f->state_size = (fmi2SerializedFMUstateSizeTYPE *)need(f, "fmi2SerializedFMUstateSize");
    f->serialize = (fmi2SerializeFMUstateTYPE *)need(f, "fmi2SerializeFMUstate");
    f->deserialize = (fmi2DeSerializeFMUstateTYPE *)need(f, "fmi2DeSerializeFMUstate");
    return 0;
}

static int instantiate(Fmu *f, int index) {
    char uri[8192];
    if (snprintf(uri, sizeof uri, "file:///%s/resources", f->dir[0] == '/' ? f->dir + 1 : f->dir) >= (int)sizeof uri) {
        fprintf(stderr, "master: the resource URI of %s is too long\n", f->id);
        return 1;
    }
    f->c = f->instantiate(f->id, fmi2CoSimulation, f->guid, uri, &callbacks, fmi2False, fmi2False);
    if (!f->c) {
        fprintf(stderr, "master: fmi2Instantiate of %s returned NULL\n", f->id);
        return 1;
    }
    for (int i = 0; i < n_params; i++)
        if (params[i].fmu == index) CHECK(f->set_real(f->c, &params[i].vr, 1, &params[i].value), "fmi2SetReal", f);
    CHECK(f->setup(f->c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment", f);
    CHECK(f->enter(f->c), "fmi2EnterInitializationMode", f);
    return 0;
}

/* Every output first, then every input: all FMUs see the values of the same instant. */
static int exchange(void) {
    static double values[MAX_ITEMS];
    for (int i = 0; i < n_links; i++) {
        Link *l = &links[i];
        CHECK(fmus[l->src].get_real(fmus[l->src].c, &l->src_vr, 1, &values[i]), "fmi2GetReal", &fmus[l->src]);
    }
    for (int i = 0; i < n_links; i++) {
        Link *l = &links[i];
        CHECK(fmus[l->dst].set_real(fmus[l->dst].c, &l->dst_vr, 1, &values[i]), "fmi2SetReal", &fmus[l->dst]);
    }
    return 0;
}

static int record(FILE *out, double t) {
    fprintf(out, "%.17g", t);
    for (int i = 0; i < n_records; i++) {
        Item *r = &records[i];
        double v;
        CHECK(fmus[r->fmu].get_real(fmus[r->fmu].c, &r->vr, 1, &v), "fmi2GetReal", &fmus[r->fmu]);
        fprintf(out, ",%.17g", v);
    }
    fprintf(out, "\n");
    return 0;
}

/* The FMU's state now, serialised and deserialised into *copy (the state itself is freed). */
static int save_state(Fmu *f, fmi2FMUstate *copy) {
    fmi2FMUstate state = NULL;
    size_t size = 0;
    CHECK(f->get_state(f->c, &state), "fmi2GetFMUstate", f);
    CHECK(f->state_size(f->c, state, &size), "fmi2SerializedFMUstateSize", f);
    fmi2Byte *bytes = malloc(size ? size : 1);
    if (!bytes) return 1;
    fmi2Status s = f->serialize(f->c, state, bytes, size);
    if (s <= fmi2Warning) s = f->deserialize(f->c, bytes, size, copy);
    free(bytes);
    CHECK(s, "fmi2SerializeFMUstate/fmi2DeSerializeFMUstate", f);
    CHECK(f->free_state(f->c, &state), "fmi2FreeFMUstate", f);
    return 0;
}

/* Back to a state of save_state, which is freed. */
static int restore_state(Fmu *f, fmi2FMUstate *copy) {
    CHECK(f->set_state(f->c, *copy), "fmi2SetFMUstate", f);
    CHECK(f->free_state(f->c, copy), "fmi2FreeFMUstate", f);
    return 0;
}

static long resident_kib(void) {
#ifdef _WIN32
    return -1;
#else
    FILE *f = fopen("/proc/self/statm", "r");
    long pages = 0, resident = 0;
    if (!f) return -1;
    if (fscanf(f, "%ld %ld", &pages, &resident) != 2) resident = -1;
    fclose(f);
    return resident * 4;
#endif
}

static int run_cycles(int cycles) {
    long before = -1;
    for (int k = 0; k < cycles; k++) {
        if (k == cycles / 10) before = resident_kib(); /* after the allocator has warmed up */
        for (int i = 0; i < n_fmus; i++) {
            Fmu *f = &fmus[i];
            if (instantiate(f, i)) return 1;
            CHECK(f->exit_init(f->c), "fmi2ExitInitializationMode", f);
            CHECK(f->do_step(f->c, 0.0, 1e-3, fmi2True), "fmi2DoStep", f);
            CHECK(f->terminate(f->c), "fmi2Terminate", f);
            f->free_instance(f->c);
        }
    }
    printf("resident_kib %ld %ld\n", before, resident_kib());
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s CONFIG OUT_CSV\n", argv[0]);
        return 2;
    }
    FILE *cfg = fopen(argv[1], "r");
    if (!cfg) {
        fprintf(stderr, "master: cannot read %s\n", argv[1]);
        return 2;
    }
    char line[4096];
    int steps = 0, cycles = 0, states = 0;
    double h = 1e-3;
    while (fgets(line, sizeof line, cfg)) {
        char word[32];
        if (sscanf(line, "%31s", word) != 1 || word[0] == '#') continue;
        if (strcmp(word, "fmu") == 0 && n_fmus < MAX_FMUS) {
            Fmu *f = &fmus[n_fmus++];
            if (sscanf(line, "fmu %2047s %255s %255s", f->dir, f->id, f->guid) != 3) return 2;
        } else if (strcmp(word, "real") == 0 && n_params < MAX_ITEMS) {
            Item *p = &params[n_params++];
            if (sscanf(line, "real %d %u %lf", &p->fmu, &p->vr, &p->value) != 3) return 2;
        } else if (strcmp(word, "connect") == 0 && n_links < MAX_ITEMS) {
            Link *l = &links[n_links++];
            if (sscanf(line, "connect %d %u %d %u", &l->src, &l->src_vr, &l->dst, &l->dst_vr) != 4) return 2;
        } else if (strcmp(word, "record") == 0 && n_records < MAX_ITEMS) {
            Item *r = &records[n_records++];
            if (sscanf(line, "record %d %u %63s", &r->fmu, &r->vr, r->label) != 3) return 2;
        } else if (strcmp(word, "steps") == 0) {
            steps = atoi(line + 5);
        } else if (strcmp(word, "step") == 0) {
            h = atof(line + 4);
        } else if (strcmp(word, "cycles") == 0) {
            cycles = atoi(line + 6);
        } else if (strcmp(word, "states") == 0) {
            states = atoi(line + 6);
        } else {
            fprintf(stderr, "master: unknown line in %s: %s", argv[1], line);
            return 2;
        }
    }
    fclose(cfg);
    for (int i = 0; i < n_fmus; i++)
        if (load(&fmus[i])) return 1;
    if (cycles) {
        int status = run_cycles(cycles);
        for (int i = 0; i < n_fmus; i++) close_library(fmus[i].lib);
        return status;
    }
    FILE *out = fopen(argv[2], "w");
    if (!out) {
        fprintf(stderr, "master: cannot write %s\n", argv[2]);
        return 2;
    }
    fprintf(out, "time");
    for (int i = 0; i < n_records; i++) fprintf(out, ",%s", records[i].label);
    fprintf(out, "\n");
    for (int i = 0; i < n_fmus; i++)
        if (instantiate(&fmus[i], i)) return 1;
    if (exchange()) return 1; /* initial values along the connections */
    for (int i = 0; i < n_fmus; i++) CHECK(fmus[i].exit_init(fmus[i].c), "fmi2ExitInitializationMode", &fmus[i]);
    if (exchange() || record(out, 0.0)) return 1;
    for (int k = 0; k < steps; k++) {
        if (states > 0 && k % states == 0) { /* a step taken back */
            fmi2FMUstate saved[MAX_FMUS] = {NULL};
            for (int i = 0; i < n_fmus; i++)
                if (save_state(&fmus[i], &saved[i])) return 1;
            for (int i = 0; i < n_fmus; i++)
                CHECK(fmus[i].do_step(fmus[i].c, k * h, h, fmi2False), "fmi2DoStep", &fmus[i]);
            for (int i = 0; i < n_fmus; i++)
                if (restore_state(&fmus[i], &saved[i])) return 1;
        }
        for (int i = 0; i < n_fmus; i++) CHECK(fmus[i].do_step(fmus[i].c, k * h, h, fmi2True), "fmi2DoStep", &fmus[i]);
        if (record(out, (k + 1) * h) || exchange()) return 1;
    }
    fclose(out);
    for (int i = 0; i < n_fmus; i++) {
        CHECK(fmus[i].terminate(fmus[i].c), "fmi2Terminate", &fmus[i]);
        fmus[i].free_instance(fmus[i].c);
        close_library(fmus[i].lib);
    }
    return 0;
}
