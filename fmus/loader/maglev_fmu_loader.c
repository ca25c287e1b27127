/* The linux64 binary of the maglev FMUs: a small loader in front of pythonfmu's binary.
 *
 * pythonfmu's binary runs the FMU's Python code in the Python interpreter of the host process.
 * It does not link libpython, so a host with no Python inside cannot load it ("undefined
 * symbol: _Py_NoneStruct"), it keeps the reason of a failure from a host that did not ask for
 * debug logging, and its process exit is unsafe (docs/pythonfmu_defects.md). fmus/build.py
 * compiles this file with the system C compiler and ships it as
 * binaries/linux64/<modelIdentifier>.so, with pythonfmu's binary beside it as
 * <modelIdentifier>.pythonfmu.so and the build Python's location in
 * resources/maglev_python.txt. At the first fmi2Instantiate it
 *
 *  1. loads, only when the host process has no Python (no Py_IsInitialized in its global
 *     scope), the libpython named in maglev_python.txt with RTLD_GLOBAL, and starts the
 *     interpreter itself, with PYTHONHOME and PYTHONPATH set to the build Python's while it
 *     starts (what the host had is put back right after), so the FMU finds numpy, scipy and
 *     numba where it was built; a Python host (fmpy, libcosimpy, our master) keeps its own
 *     interpreter, exactly as with pythonfmu's binary alone. The interpreter the loader
 *     starts has no signal handlers (Py_InitializeEx(0)) and is never finalised: pythonfmu
 *     would call Py_Finalize at exit, and extension modules crash in it (scipy's _uarray
 *     frees a type it still references: a segfault in every C host that ran the guideway);
 *     its output is unbuffered (PYTHONUNBUFFERED), so nothing is lost at exit. If that Python's
 *     PYTHONHOME is gone it fails cleanly (Python would abort the host); if its executable or a
 *     folder of its module path is gone (a deleted venv), it warns, once, which Python and which
 *     module path it runs with instead;
 *  2. loads pythonfmu's binary and forwards every fmi2 function to it;
 *  3. registers an exit handler that calls pythonfmu's finalizePythonInterpreter() before
 *     the C++ static destructors run: pythonfmu releases its interpreter helper (a static
 *     std::shared_ptr) in a static destructor, and then again from its ELF destructor, on the
 *     freed block, which corrupts the heap at every process exit that did not dlclose it.
 *
 * And on every call it
 *  - passes errors, warnings and discards to the host's logger whatever loggingOn says
 *    (pythonfmu drops every message, the text of a Python exception included, unless debug
 *    logging is on); debug messages (status OK) only when the host asked for them;
 *  - never calls pythonfmu again for an instance that returned fmi2Fatal: pythonfmu has
 *    already released that instance's Python objects, and freeing it would release them twice.
 * This library is linked with -z nodelete: a host's dlclose keeps it (and pythonfmu's binary,
 * and Python) loaded, so the exit handler and the Python objects of the FMU stay valid.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <limits.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>

#include "fmi2Functions.h"

#define LOADER "maglev-loader"
#define RECORD "maglev_python.txt" /* in resources/, written by fmus/build.py */

/* --- pythonfmu's functions -------------------------------------------------------------- */
static struct {
    fmi2InstantiateTYPE *Instantiate;
    fmi2FreeInstanceTYPE *FreeInstance;
    fmi2SetupExperimentTYPE *SetupExperiment;
    fmi2EnterInitializationModeTYPE *EnterInitializationMode;
    fmi2ExitInitializationModeTYPE *ExitInitializationMode;
    fmi2TerminateTYPE *Terminate;
    fmi2ResetTYPE *Reset;
    fmi2GetRealTYPE *GetReal;
    fmi2GetIntegerTYPE *GetInteger;
    fmi2GetBooleanTYPE *GetBoolean;
    fmi2GetStringTYPE *GetString;
    fmi2SetRealTYPE *SetReal;
    fmi2SetIntegerTYPE *SetInteger;
    fmi2SetBooleanTYPE *SetBoolean;
    fmi2SetStringTYPE *SetString;
    fmi2GetFMUstateTYPE *GetFMUstate;
    fmi2SetFMUstateTYPE *SetFMUstate;
    fmi2FreeFMUstateTYPE *FreeFMUstate;
    fmi2SerializedFMUstateSizeTYPE *SerializedFMUstateSize;
    fmi2SerializeFMUstateTYPE *SerializeFMUstate;
    fmi2DeSerializeFMUstateTYPE *DeSerializeFMUstate;
    fmi2GetDirectionalDerivativeTYPE *GetDirectionalDerivative;
    fmi2SetRealInputDerivativesTYPE *SetRealInputDerivatives;
    fmi2GetRealOutputDerivativesTYPE *GetRealOutputDerivatives;
    fmi2DoStepTYPE *DoStep;
    fmi2CancelStepTYPE *CancelStep;
    fmi2GetStatusTYPE *GetStatus;
    fmi2GetRealStatusTYPE *GetRealStatus;
    fmi2GetIntegerStatusTYPE *GetIntegerStatus;
    fmi2GetBooleanStatusTYPE *GetBooleanStatus;
    fmi2GetStringStatusTYPE *GetStringStatus;
} R;

/* --- the Python C-API functions the loader itself calls (found in the process) ------------ */
static struct {
    int (*IsInitialized)(void);
    void (*InitializeEx)(int);
    void *(*Eval_SaveThread)(void);
} Py;

static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;
static void *g_real;                   /* pythonfmu's binary, once loaded */
static void (*g_finalize)(void);       /* its finalizePythonInterpreter */
static int g_own_python;               /* 1: this loader loaded libpython (the host had none) */
static char g_folder[PATH_MAX];        /* binaries/linux64 of this FMU */
static char g_stem[256];               /* <modelIdentifier> */
static char g_record_path[PATH_MAX + 64]; /* resources/maglev_python.txt */
static char g_libpython[PATH_MAX], g_home[PATH_MAX], g_version[64], g_executable[PATH_MAX];
static char *g_pythonpath;             /* from the record, ':'-separated */

/* One instance: pythonfmu's component and what the loader keeps for it. */
typedef struct {
    fmi2Component real;
    fmi2CallbackFunctions callbacks; /* given to pythonfmu: logger = forward_log, env = this */
    fmi2CallbackLogger host_logger;
    fmi2ComponentEnvironment host_env;
    char name[256];
    int debug;          /* the host asked for debug messages (loggingOn, fmi2SetDebugLogging) */
    size_t n_categories;
    char **categories;  /* debug categories the host asked for (none: all) */
    int failed;         /* pythonfmu returned fmi2Fatal: it must not see this instance again */
} Instance;

/* FMI's logger takes a printf format: a message is passed with its '%' doubled. */
static void log_to(fmi2CallbackLogger logger, fmi2ComponentEnvironment env, const char *name, fmi2Status status,
                   const char *category, const char *message)
{
    if (!logger || !message) return;
    size_t n = strlen(message), extra = 0;
    for (size_t i = 0; i < n; i++) extra += message[i] == '%';
    char *text = malloc(n + extra + 1);
    if (!text) return;
    char *p = text;
    for (size_t i = 0; i < n; i++) {
        *p++ = message[i];
        if (message[i] == '%') *p++ = '%';
    }
    *p = 0;
    logger(env, name, status, category, text);
    free(text);
}

static int wanted(const Instance *inst, fmi2Status status, const char *category)
{
    if (status == fmi2Warning || status == fmi2Discard || status == fmi2Error || status == fmi2Fatal) return 1;
    if (!inst->debug) return 0;
    if (inst->n_categories == 0) return 1;
    for (size_t i = 0; i < inst->n_categories; i++)
        if (category && strcmp(category, inst->categories[i]) == 0) return 1;
    return 0;
}

/* The logger pythonfmu calls (it never passes printf arguments: its message is plain text). */
static void forward_log(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                        fmi2String message, ...)
{
    Instance *inst = (Instance *)env;
    if (!inst || !wanted(inst, status, category)) return;
    log_to(inst->host_logger, inst->host_env, name, status, category, message);
}

static void loader_log(const fmi2CallbackFunctions *cb, const char *name, fmi2Status status, const char *fmt, va_list args)
{
    char text[8192];
    vsnprintf(text, sizeof text, fmt, args);
    if (cb && cb->logger)
        log_to(cb->logger, cb->componentEnvironment, name, status, LOADER, text);
    else
        fprintf(stderr, "%s: %s\n", LOADER, text);
}

static void loader_error(const fmi2CallbackFunctions *cb, const char *name, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
static void loader_error(const fmi2CallbackFunctions *cb, const char *name, const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    loader_log(cb, name, fmi2Fatal, fmt, args);
    va_end(args);
}

static void loader_warning(const fmi2CallbackFunctions *cb, const char *name, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
static void loader_warning(const fmi2CallbackFunctions *cb, const char *name, const char *fmt, ...)
{
    va_list args;
    va_start(args, fmt);
    loader_log(cb, name, fmi2Warning, fmt, args);
    va_end(args);
}

/* --- finding ourselves, the record and pythonfmu's binary ----------------------------------- */
static int locate_self(void)
{
    Dl_info info;
    char path[PATH_MAX];
    if (!dladdr((void *)&locate_self, &info) || !info.dli_fname || !realpath(info.dli_fname, path)) return -1;
    char *slash = strrchr(path, '/');
    if (!slash) return -1;
    *slash = 0;
    snprintf(g_folder, sizeof g_folder, "%s", path);
    snprintf(g_stem, sizeof g_stem, "%s", slash + 1);
    char *dot = strstr(g_stem, ".so");
    if (dot) *dot = 0;
    /* binaries/linux64/ -> the FMU's root -> resources/ */
    snprintf(g_record_path, sizeof g_record_path, "%s/../../resources/" RECORD, g_folder);
    return 0;
}

static char *trim(char *s)
{
    size_t n = strlen(s);
    while (n && (s[n - 1] == '\n' || s[n - 1] == '\r' || s[n - 1] == ' ')) s[--n] = 0;
    return s;
}

/* key=value lines; '#' starts a comment line. Missing file: no Python recorded. */
static void read_record(void)
{
    FILE *f = fopen(g_record_path, "r");
    if (!f) return;
    char *line = NULL;
    size_t cap = 0;
    while (getline(&line, &cap, f) > 0) {
        if (line[0] == '#') continue;
        char *eq = strchr(line, '=');
        if (!eq) continue;
        *eq = 0;
        char *value = trim(eq + 1);
        if (!strcmp(line, "libpython")) snprintf(g_libpython, sizeof g_libpython, "%s", value);
        else if (!strcmp(line, "home")) snprintf(g_home, sizeof g_home, "%s", value);
        else if (!strcmp(line, "version")) snprintf(g_version, sizeof g_version, "%s", value);
        else if (!strcmp(line, "executable")) snprintf(g_executable, sizeof g_executable, "%s", value);
        else if (!strcmp(line, "path")) {
            free(g_pythonpath);
            g_pythonpath = strdup(value);
        }
    }
    free(line);
    fclose(f);
}

/* --- is the recorded Python still there? ----------------------------------------------------- */
static int exists(const char *path)
{
    struct stat st;
    return path && path[0] && stat(path, &st) == 0;
}

/* Append the entries of the ':'-separated list that exist (want_present 1) or are gone (0) to
 * out, separated by sep. */
static void pick_entries(const char *list, int want_present, char *out, size_t cap, const char *sep)
{
    if (!list) return;
    char *copy = strdup(list);
    if (!copy) return;
    char *save = NULL;
    for (char *entry = strtok_r(copy, ":", &save); entry; entry = strtok_r(NULL, ":", &save)) {
        if (exists(entry) != want_present) continue;
        size_t used = strlen(out);
        snprintf(out + used, cap - used, "%s%s", used ? sep : "", entry);
    }
    free(copy);
}

/* Before the loader starts the recorded Python (the host has none). Its PYTHONHOME gone: an
 * error (Python would abort the host process at start). Its executable or a folder of its module
 * path gone (a deleted or moved venv): a warning, once, saying which Python runs instead, since
 * the interpreter then takes numpy, scipy and numba from whatever site-packages it finds. */
static int check_recorded_python(const fmi2CallbackFunctions *cb, const char *name)
{
    char gone[8192] = "";
    pick_entries(g_home, 0, gone, sizeof gone, ", ");
    if (gone[0]) {
        loader_error(cb, name,
                     "the Python this FMU was built with is gone: its PYTHONHOME %s does not exist (%s); "
                     "rebuild the FMU (maglev build) with a Python that exists, or run it in a Python host",
                     gone, g_record_path);
        return -1;
    }
    if (g_executable[0] && !exists(g_executable)) snprintf(gone, sizeof gone, "%s", g_executable);
    pick_entries(g_pythonpath, 0, gone, sizeof gone, ", ");
    if (gone[0]) {
        char left[8192] = "";
        pick_entries(g_pythonpath, 1, left, sizeof left, ":");
        loader_warning(cb, name,
                       "the Python this FMU was built with is gone in part (missing: %s); it runs in Python %s "
                       "(%s, PYTHONHOME=%s) with what is left of its module path (%s) and that Python's own "
                       "site-packages, so numpy, scipy and numba come from there if at all; rebuild the FMU "
                       "(maglev build) to record a Python that exists",
                       gone, g_version, g_libpython, g_home, left[0] ? left : "nothing");
    }
    return 0;
}

static void at_exit(void);

#define RESOLVE(field, symbol)                                   \
    do {                                                         \
        *(void **)(&R.field) = dlsym(g_real, symbol);            \
        if (!R.field) {                                          \
            loader_error(cb, name, "%s has no %s", path, symbol); \
            return -1;                                           \
        }                                                        \
    } while (0)

/* Called with g_lock held. 0 when pythonfmu's binary is loaded. */
static int load(const fmi2CallbackFunctions *cb, const char *name)
{
    if (g_real) return 0;
    if (!g_folder[0] && locate_self() != 0) {
        loader_error(cb, name, "cannot find the folder of its own binary");
        return -1;
    }
    read_record();
    if (!dlsym(RTLD_DEFAULT, "Py_IsInitialized")) { /* no Python in this process: bring ours */
        if (!g_libpython[0]) {
            loader_error(cb, name,
                         "this process has no Python and %s names no libpython (the FMU was built without one); "
                         "run it in a Python host or preload libpython (docs/native.md)",
                         g_record_path);
            return -1;
        }
        if (check_recorded_python(cb, name) != 0) return -1;
        if (!dlopen(g_libpython, RTLD_NOW | RTLD_GLOBAL)) {
            loader_error(cb, name, "cannot load the Python the FMU was built with (%s %s): %s", g_version, g_libpython,
                         dlerror());
            return -1;
        }
        g_own_python = 1;
    }
    *(void **)(&Py.IsInitialized) = dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    *(void **)(&Py.InitializeEx) = dlsym(RTLD_DEFAULT, "Py_InitializeEx");
    *(void **)(&Py.Eval_SaveThread) = dlsym(RTLD_DEFAULT, "PyEval_SaveThread");

    char path[PATH_MAX + 300];
    snprintf(path, sizeof path, "%s/%s.pythonfmu.so", g_folder, g_stem);
    g_real = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!g_real) {
        loader_error(cb, name, "cannot load pythonfmu's binary: %s", dlerror());
        return -1;
    }
    RESOLVE(Instantiate, "fmi2Instantiate");
    RESOLVE(FreeInstance, "fmi2FreeInstance");
    RESOLVE(SetupExperiment, "fmi2SetupExperiment");
    RESOLVE(EnterInitializationMode, "fmi2EnterInitializationMode");
    RESOLVE(ExitInitializationMode, "fmi2ExitInitializationMode");
    RESOLVE(Terminate, "fmi2Terminate");
    RESOLVE(Reset, "fmi2Reset");
    RESOLVE(GetReal, "fmi2GetReal");
    RESOLVE(GetInteger, "fmi2GetInteger");
    RESOLVE(GetBoolean, "fmi2GetBoolean");
    RESOLVE(GetString, "fmi2GetString");
    RESOLVE(SetReal, "fmi2SetReal");
    RESOLVE(SetInteger, "fmi2SetInteger");
    RESOLVE(SetBoolean, "fmi2SetBoolean");
    RESOLVE(SetString, "fmi2SetString");
    RESOLVE(GetFMUstate, "fmi2GetFMUstate");
    RESOLVE(SetFMUstate, "fmi2SetFMUstate");
    RESOLVE(FreeFMUstate, "fmi2FreeFMUstate");
    RESOLVE(SerializedFMUstateSize, "fmi2SerializedFMUstateSize");
    RESOLVE(SerializeFMUstate, "fmi2SerializeFMUstate");
    RESOLVE(DeSerializeFMUstate, "fmi2DeSerializeFMUstate");
    RESOLVE(GetDirectionalDerivative, "fmi2GetDirectionalDerivative");
    RESOLVE(SetRealInputDerivatives, "fmi2SetRealInputDerivatives");
    RESOLVE(GetRealOutputDerivatives, "fmi2GetRealOutputDerivatives");
    RESOLVE(DoStep, "fmi2DoStep");
    RESOLVE(CancelStep, "fmi2CancelStep");
    RESOLVE(GetStatus, "fmi2GetStatus");
    RESOLVE(GetRealStatus, "fmi2GetRealStatus");
    RESOLVE(GetIntegerStatus, "fmi2GetIntegerStatus");
    RESOLVE(GetBooleanStatus, "fmi2GetBooleanStatus");
    RESOLVE(GetStringStatus, "fmi2GetStringStatus");
    *(void **)(&g_finalize) = dlsym(g_real, "finalizePythonInterpreter");
    /* registered after pythonfmu's binary has registered its static destructors: runs before them */
    atexit(at_exit);
    return 0;
}

static void at_exit(void)
{
    /* pythonfmu's finalizePythonInterpreter() releases its interpreter helper (pyState = nullptr).
     * pythonfmu never started the interpreter here (the host or start_python did), so that only
     * joins a thread that ended long ago: no Python code runs, whatever instances are left.
     * Afterwards both pythonfmu's static destructor and its ELF destructor find an empty pointer. */
    if (g_finalize) g_finalize();
}

static int python_alive(void) { return !Py.IsInitialized || Py.IsInitialized(); }

/* --- environment for the interpreter this loader starts ------------------------------------ */
typedef struct {
    char *home, *path, *unbuffered;
    int had_home, had_path, had_unbuffered;
} SavedEnv;

static char *dup_env(const char *key, int *had)
{
    const char *v = getenv(key);
    *had = v != NULL;
    return v ? strdup(v) : NULL;
}

static void put_env(SavedEnv *saved)
{
    saved->home = dup_env("PYTHONHOME", &saved->had_home);
    saved->path = dup_env("PYTHONPATH", &saved->had_path);
    saved->unbuffered = dup_env("PYTHONUNBUFFERED", &saved->had_unbuffered);
    if (g_home[0]) setenv("PYTHONHOME", g_home, 1);
    if (g_pythonpath && g_pythonpath[0]) setenv("PYTHONPATH", g_pythonpath, 1);
    setenv("PYTHONUNBUFFERED", "1", 1);
}

static void put_back(const char *key, int had, char *value)
{
    if (had) setenv(key, value, 1);
    else unsetenv(key);
    free(value);
}

static void restore_env(SavedEnv *saved)
{
    put_back("PYTHONHOME", saved->had_home, saved->home);
    put_back("PYTHONPATH", saved->had_path, saved->path);
    put_back("PYTHONUNBUFFERED", saved->had_unbuffered, saved->unbuffered);
}

/* Start the interpreter (called with g_lock held, when there is Python in the process but it
 * is not initialised): before pythonfmu would, so that pythonfmu never owns it and never
 * finalises it. The thread state is released (pythonfmu takes the GIL for every call) and
 * kept: the interpreter lives until the process ends. */
static int start_python(const fmi2CallbackFunctions *cb, const char *name)
{
    if (!Py.IsInitialized || !Py.InitializeEx || !Py.Eval_SaveThread) {
        loader_error(cb, name, "the Python in this process lacks Py_InitializeEx or PyEval_SaveThread");
        return -1;
    }
    SavedEnv saved = {0};
    if (g_own_python) put_env(&saved);
    Py.InitializeEx(0); /* 0: no signal handlers in the host */
    if (g_own_python) restore_env(&saved);
    if (!Py.IsInitialized()) {
        loader_error(cb, name, "Python %s (%s, PYTHONHOME=%s) did not start", g_version, g_libpython, g_home);
        return -1;
    }
    Py.Eval_SaveThread();
    return 0;
}

/* --- FMI 2.0 functions ---------------------------------------------------------------------- */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID, fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions *functions, fmi2Boolean visible, fmi2Boolean loggingOn)
{
    const char *name = instanceName ? instanceName : "";
    pthread_mutex_lock(&g_lock);
    if (load(functions, name) != 0) {
        pthread_mutex_unlock(&g_lock);
        return NULL;
    }
    Instance *inst = calloc(1, sizeof *inst);
    if (!inst) {
        pthread_mutex_unlock(&g_lock);
        return NULL;
    }
    snprintf(inst->name, sizeof inst->name, "%s", name);
    inst->host_logger = functions ? functions->logger : NULL;
    inst->host_env = functions ? functions->componentEnvironment : NULL;
    inst->debug = loggingOn == fmi2True;
    fmi2CallbackFunctions own = {forward_log, functions ? functions->allocateMemory : calloc,
                                 functions ? functions->freeMemory : free, NULL, inst};
    memcpy((void *)&inst->callbacks, &own, sizeof own);

    if (!Py.IsInitialized() && start_python(functions, name) != 0) {
        pthread_mutex_unlock(&g_lock);
        free(inst);
        return NULL;
    }
    /* pythonfmu always logs to forward_log, which passes on what the host wants */
    inst->real = R.Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, &inst->callbacks, visible, fmi2True);
    pthread_mutex_unlock(&g_lock);

    if (!inst->real) {
        if (g_own_python)
            loader_error(functions, name, "the FMU's Python code failed in Python %s (%s, PYTHONHOME=%s)", g_version,
                         g_libpython, g_home);
        else
            loader_error(functions, name, "the FMU's Python code failed in the Python interpreter of the host process");
        free(inst);
        return NULL;
    }
    return inst;
}

static void free_categories(Instance *inst)
{
    for (size_t i = 0; i < inst->n_categories; i++) free(inst->categories[i]);
    free(inst->categories);
    inst->categories = NULL;
    inst->n_categories = 0;
}

void fmi2FreeInstance(fmi2Component c)
{
    Instance *inst = (Instance *)c;
    if (!inst) return;
    /* after fmi2Fatal pythonfmu has released the instance's Python objects already; after Python
     * has been finalised there is nothing left to free. Either way: leave pythonfmu's part. */
    if (!inst->failed && python_alive()) R.FreeInstance(inst->real);
    free_categories(inst);
    free(inst);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[])
{
    Instance *inst = (Instance *)c;
    if (!inst) return fmi2Error;
    free_categories(inst);
    inst->debug = loggingOn == fmi2True;
    if (inst->debug && nCategories > 0 && categories) {
        inst->categories = calloc(nCategories, sizeof *inst->categories);
        if (!inst->categories) return fmi2Error;
        for (size_t i = 0; i < nCategories; i++) inst->categories[i] = strdup(categories[i] ? categories[i] : "");
        inst->n_categories = nCategories;
    }
    return fmi2OK; /* pythonfmu keeps logging everything to forward_log, which filters */
}

/* Forward a call to pythonfmu's instance; after a fatal status it never sees the instance again. */
#define INSTANCE                                                                                    \
    Instance *inst = (Instance *)c;                                                                 \
    if (!inst) return fmi2Error;                                                                    \
    if (inst->failed) {                                                                             \
        log_to(inst->host_logger, inst->host_env, inst->name, fmi2Fatal, LOADER,                    \
               "the instance failed before (fmi2Fatal): only fmi2FreeInstance is allowed");         \
        return fmi2Fatal;                                                                           \
    }
#define FORWARD(call)                           \
    do {                                        \
        fmi2Status s_ = (call);                 \
        if (s_ == fmi2Fatal) inst->failed = 1;  \
        return s_;                              \
    } while (0)

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime)
{
    INSTANCE
    FORWARD(R.SetupExperiment(inst->real, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime));
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c)
{
    INSTANCE
    FORWARD(R.EnterInitializationMode(inst->real));
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c)
{
    INSTANCE
    FORWARD(R.ExitInitializationMode(inst->real));
}

fmi2Status fmi2Terminate(fmi2Component c)
{
    INSTANCE
    FORWARD(R.Terminate(inst->real));
}

fmi2Status fmi2Reset(fmi2Component c)
{
    INSTANCE
    FORWARD(R.Reset(inst->real));
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[])
{
    INSTANCE
    FORWARD(R.GetReal(inst->real, vr, nvr, value));
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[])
{
    INSTANCE
    FORWARD(R.GetInteger(inst->real, vr, nvr, value));
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[])
{
    INSTANCE
    FORWARD(R.GetBoolean(inst->real, vr, nvr, value));
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[])
{
    INSTANCE
    FORWARD(R.GetString(inst->real, vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[])
{
    INSTANCE
    FORWARD(R.SetReal(inst->real, vr, nvr, value));
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[])
{
    INSTANCE
    FORWARD(R.SetInteger(inst->real, vr, nvr, value));
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[])
{
    INSTANCE
    FORWARD(R.SetBoolean(inst->real, vr, nvr, value));
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[])
{
    INSTANCE
    FORWARD(R.SetString(inst->real, vr, nvr, value));
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    INSTANCE
    FORWARD(R.GetFMUstate(inst->real, state));
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate state)
{
    INSTANCE
    FORWARD(R.SetFMUstate(inst->real, state));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *state)
{
    INSTANCE
    if (!state || !*state) return fmi2OK;
    fmi2Status s = R.FreeFMUstate(inst->real, state);
    if (s == fmi2OK) *state = NULL; /* FMI 2.0: the pointer is set to NULL */
    if (s == fmi2Fatal) inst->failed = 1;
    return s;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate state, size_t *size)
{
    INSTANCE
    FORWARD(R.SerializedFMUstateSize(inst->real, state, size));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate state, fmi2Byte serializedState[], size_t size)
{
    INSTANCE
    FORWARD(R.SerializeFMUstate(inst->real, state, serializedState, size));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate *state)
{
    INSTANCE
    FORWARD(R.DeSerializeFMUstate(inst->real, serializedState, size, state));
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[])
{
    INSTANCE
    FORWARD(R.GetDirectionalDerivative(inst->real, vUnknown_ref, nUnknown, vKnown_ref, nKnown, dvKnown, dvUnknown));
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[])
{
    INSTANCE
    FORWARD(R.SetRealInputDerivatives(inst->real, vr, nvr, order, value));
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[])
{
    INSTANCE
    FORWARD(R.GetRealOutputDerivatives(inst->real, vr, nvr, order, value));
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentCommunicationPoint)
{
    INSTANCE
    FORWARD(R.DoStep(inst->real, currentCommunicationPoint, communicationStepSize,
                     noSetFMUStatePriorToCurrentCommunicationPoint));
}

fmi2Status fmi2CancelStep(fmi2Component c)
{
    INSTANCE
    FORWARD(R.CancelStep(inst->real));
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    INSTANCE
    FORWARD(R.GetStatus(inst->real, s, value));
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    INSTANCE
    FORWARD(R.GetRealStatus(inst->real, s, value));
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    INSTANCE
    FORWARD(R.GetIntegerStatus(inst->real, s, value));
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    INSTANCE
    FORWARD(R.GetBooleanStatus(inst->real, s, value));
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    INSTANCE
    FORWARD(R.GetStringStatus(inst->real, s, value));
}
