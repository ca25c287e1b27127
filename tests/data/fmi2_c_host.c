/* A minimal FMI 2.0 co-simulation host in C, as Simulink, Dymola or OpenModelica load an FMU:
 * dlopen the FMU's binary, instantiate, initialise, step, read a few reals, free; then the
 * next FMU in the same process; then exit.
 *
 *   fmi2_c_host STEPS STEP_S UNZIPDIR MODEL_IDENTIFIER GUID VRS [UNZIPDIR MODEL_IDENTIFIER GUID VRS ...]
 *
 * VRS: comma-separated value references to read after the last step ("-": none). Prints one
 * line per logged message to stderr and "modelIdentifier vr value" lines to stdout. Exit 0
 * only if every call returned fmi2OK (or fmi2Warning); a failing call prints which one and
 * exits 1. tests/test_native.py compiles this file with the system C compiler and runs it
 * with an empty environment (env -i).
 */
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...)
{
    (void)env;
    char text[4096];
    va_list args;
    va_start(args, message);
    vsnprintf(text, sizeof text, message, args);
    va_end(args);
    fprintf(stderr, "[%s] status %d %s: %s\n", name ? name : "?", (int)status, category ? category : "", text);
}

static void *need(void *lib, const char *name)
{
    void *f = dlsym(lib, name);
    if (!f) {
        fprintf(stderr, "host: %s not found: %s\n", name, dlerror());
        exit(1);
    }
    return f;
}

#define CHECK(call, what)                                                                \
    do {                                                                                 \
        fmi2Status s_ = (call);                                                          \
        if (s_ > fmi2Warning) {                                                          \
            fprintf(stderr, "host: %s of %s returned status %d\n", what, id, (int)s_); \
            return 1;                                                                    \
        }                                                                                \
    } while (0)

/* Load one FMU, run it for `steps` steps of `h`, print the values of `vrs` (comma-separated
 * value references, "-" for none) as "label vr value" lines. 0 if all went well. */
static int run_fmu(const char *dir, const char *id, const char *guid, const char *vrs, int steps, double h)
{
    char path[4096], uri[4200];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    snprintf(uri, sizeof uri, "file://%s/resources", dir);

    void *lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!lib) {
        fprintf(stderr, "host: dlopen failed: %s\n", dlerror());
        return 1;
    }
    fmi2InstantiateTYPE *instantiate = (fmi2InstantiateTYPE *)need(lib, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)need(lib, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)need(lib, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_init = (fmi2ExitInitializationModeTYPE *)need(lib, "fmi2ExitInitializationMode");
    fmi2DoStepTYPE *do_step = (fmi2DoStepTYPE *)need(lib, "fmi2DoStep");
    fmi2GetRealTYPE *get_real = (fmi2GetRealTYPE *)need(lib, "fmi2GetReal");
    fmi2TerminateTYPE *terminate = (fmi2TerminateTYPE *)need(lib, "fmi2Terminate");
    fmi2FreeInstanceTYPE *free_instance = (fmi2FreeInstanceTYPE *)need(lib, "fmi2FreeInstance");

    static fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
    fmi2Component c = instantiate(id, fmi2CoSimulation, guid, uri, &callbacks, fmi2False, fmi2False);
    if (!c) {
        fprintf(stderr, "host: fmi2Instantiate of %s returned NULL\n", id);
        return 1;
    }
    CHECK(setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment");
    CHECK(enter(c), "fmi2EnterInitializationMode");
    CHECK(exit_init(c), "fmi2ExitInitializationMode");
    for (int k = 0; k < steps; k++) {
        CHECK(do_step(c, k * h, h, fmi2True), "fmi2DoStep");
    }
    if (strcmp(vrs, "-") != 0) {
        char *list = strdup(vrs);
        for (char *tok = strtok(list, ","); tok; tok = strtok(NULL, ",")) {
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(tok, NULL, 10);
            fmi2Real value = 0.0;
            CHECK(get_real(c, &vr, 1, &value), "fmi2GetReal");
            printf("%s %u %.17g\n", id, vr, value);
        }
        free(list);
    }
    CHECK(terminate(c), "fmi2Terminate");
    free_instance(c);
    return 0; /* the library stays loaded, as most tools leave it until exit */
}

int main(int argc, char **argv)
{
    if (argc < 7 || (argc - 3) % 4 != 0) {
        fprintf(stderr, "usage: %s STEPS STEP_S UNZIPDIR MODEL_IDENTIFIER GUID VRS [UNZIPDIR MODEL_IDENTIFIER GUID VRS ...]\n",
                argv[0]);
        return 2;
    }
    int steps = atoi(argv[1]);
    double h = atof(argv[2]);
    for (int i = 3; i < argc; i += 4) {
        if (run_fmu(argv[i], argv[i + 1], argv[i + 2], argv[i + 3], steps, h) != 0) return 1;
    }
    fflush(stdout);
    return 0;
}
