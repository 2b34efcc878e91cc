/* The native loader that is each FMU's binaries/linux64/<modelIdentifier>.so (issue 12).
 *
 * pythonfmu's binary (kept beside this one as <modelIdentifier>.pythonfmu.so) leaves the Python C API undefined
 * and expects the host process to be a Python interpreter. This loader makes the FMU usable from any native
 * FMI 2.0 host: before the first instance it picks a Python runtime, checks it (version, shared libpython,
 * numpy), loads its libpython with global symbols, starts the interpreter *as that interpreter* (PyConfig
 * executable = its path, so it finds its own standard library and site-packages, a venv's included), releases
 * the GIL and then loads pythonfmu's binary, to which every FMI function is forwarded.
 *
 * Which Python: $HLTST_FMU_PYTHON if set (only that one); else the interpreter that built the FMU
 * (resources/hltst_python.txt); else python3 on PATH. When the host already runs an interpreter (fmpy,
 * libcosimpy, ...), that one is used and no other libpython is loaded. The loader never finalises Python.
 *
 * Exit: pythonfmu 0.7 holds its interpreter handle in a static std::shared_ptr and releases it twice at process
 * exit: exit's handlers run the C++ static destructor, then _dl_fini runs the library's ELF destructor, which
 * assigns nullptr to the destroyed shared_ptr (an invalid read and a double release: the host may abort with
 * "free(): corrupted unsorted chunks"). Its binary cannot be unloaded before that (its GNU-unique C++ symbols
 * make it NODELETE). So the loader registers an atexit handler *after* pythonfmu's binary is loaded: it runs
 * before that static destructor (exit runs handlers last-registered first; dlclose of this loader runs it
 * too) and calls pythonfmu's own exported finalizePythonInterpreter(), which empties the shared_ptr; the static
 * destructor and the ELF destructor then both find it empty, and the handle is released exactly once.
 *
 * Python.h is included for the PyConfig layout only: every Python function is called through dlsym, so this
 * library has no undefined Python symbol and loads in an empty environment.
 */
#define _GNU_SOURCE
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <limits.h>
#include <poll.h>
#include <pthread.h>
#include <signal.h>
#include <spawn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#ifdef HLTST_LOADER_FMI3 /* fmu_loader3.c: the same loader for FMI 3.0 FMUs */
#include "fmu_loader_fmi3.h"
#else
#include "fmi2Functions.h"
#endif

extern char **environ;

#define MSG_MAX 4096

#ifndef HLTST_LOADER_FMI3
typedef struct {
    fmi2GetTypesPlatformTYPE *GetTypesPlatform;
    fmi2GetVersionTYPE *GetVersion;
    fmi2SetDebugLoggingTYPE *SetDebugLogging;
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
} Forward;

static const char *const FORWARD_NAMES[] = {
    "fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2SetDebugLogging", "fmi2Instantiate", "fmi2FreeInstance",
    "fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
    "fmi2Reset", "fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal",
    "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate", "fmi2FreeFMUstate",
    "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives", "fmi2DoStep",
    "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus", "fmi2GetBooleanStatus",
    "fmi2GetStringStatus",
};
#endif

static pthread_mutex_t g_lock = PTHREAD_MUTEX_INITIALIZER;
static void *g_pythonfmu = NULL; /* pythonfmu's binary, once loaded */
static Forward g_fwd;
static int g_atexit_registered = 0;

/* ---- small helpers ------------------------------------------------------------------------------------- */

static void appendf(char *buf, size_t cap, const char *fmt, ...) {
    size_t n = strlen(buf);
    if (n + 1 >= cap) return;
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf + n, cap - n, fmt, ap);
    va_end(ap);
}

/* Folder of this library and its file stem (the model identifier). */
static int self_location(char *dir, size_t dcap, char *stem, size_t scap) {
    Dl_info info;
    if (!dladdr((void *)&self_location, &info) || !info.dli_fname) return -1;
    char path[PATH_MAX];
    if (!realpath(info.dli_fname, path)) snprintf(path, sizeof path, "%s", info.dli_fname);
    char *slash = strrchr(path, '/');
    const char *base = slash ? slash + 1 : path;
    snprintf(stem, scap, "%s", base);
    char *dot = strstr(stem, ".so");
    if (dot) *dot = '\0';
    if (slash) {
        *slash = '\0';
        snprintf(dir, dcap, "%s", path[0] ? path : "/");
    } else {
        snprintf(dir, dcap, ".");
    }
    return 0;
}

/* The interpreter recorded at build time: first line "executable <path>" of resources/hltst_python.txt. */
static int recorded_python(const char *bindir, char *out, size_t cap) {
    char path[PATH_MAX];
    snprintf(path, sizeof path, "%s/../../resources/hltst_python.txt", bindir);
    FILE *f = fopen(path, "r");
    if (!f) return -1;
    char line[PATH_MAX + 32];
    int found = -1;
    while (fgets(line, sizeof line, f)) {
        if (strncmp(line, "executable ", 11) == 0) {
            line[strcspn(line, "\r\n")] = '\0';
            snprintf(out, cap, "%s", line + 11);
            found = 0;
            break;
        }
    }
    fclose(f);
    return found;
}

static int which_python3(char *out, size_t cap) {
    const char *path = getenv("PATH");
    if (!path || !*path) return -1;
    char buf[PATH_MAX];
    const char *p = path;
    while (*p) {
        size_t n = strcspn(p, ":");
        if (n > 0 && n < sizeof buf - 16) {
            snprintf(buf, sizeof buf, "%.*s/python3", (int)n, p);
            if (access(buf, X_OK) == 0) {
                snprintf(out, cap, "%s", buf);
                return 0;
            }
        }
        p += n;
        if (*p == ':') p++;
    }
    return -1;
}

/* ---- probing a candidate interpreter ----------------------------------------------------------------------- */

static const char PROBE[] =
    "import os, sys\n"
    "v = sys.version_info\n"
    "print('version %d %d' % (v[0], v[1]))\n"
    "print('abiflags ' + (getattr(sys, 'abiflags', '') or '-'))\n"
    "import sysconfig\n"
    "d = sysconfig.get_config_var('LIBDIR') or ''\n"
    "lib = ''\n"
    "for n in (sysconfig.get_config_var('INSTSONAME'), sysconfig.get_config_var('LDLIBRARY'),\n"
    "          'libpython%d.%d.so.1.0' % (v[0], v[1]), 'libpython%d.%d.so' % (v[0], v[1])):\n"
    "    if n and '.so' in n and os.path.isfile(os.path.join(d, n)):\n"
    "        lib = os.path.join(d, n)\n"
    "        break\n"
    "print('libpython ' + (lib or '-'))\n"
    "try:\n"
    "    import numpy\n"
    "    print('numpy ok')\n"
    "except Exception as e:\n"
    "    print('numpy ' + ((str(e).splitlines() or [type(e).__name__])[0] or 'import failed'))\n";

typedef struct {
    int major, minor;
    char abiflags[16];
    char libpython[PATH_MAX];
    char numpy[256];
} Probe;

/* Run `python -c PROBE` (no shell), read at most 8 kB within 60 s. Returns 0 and fills *p, or -1 with why. */
static int probe_python(const char *python, Probe *p, char *why, size_t wcap) {
    struct stat st;
    if (stat(python, &st) != 0) {
        snprintf(why, wcap, "%s", strerror(errno));
        return -1;
    }
    if (!S_ISREG(st.st_mode) || access(python, X_OK) != 0) {
        snprintf(why, wcap, "not an executable file");
        return -1;
    }
    int fds[2];
    if (pipe(fds) != 0) {
        snprintf(why, wcap, "pipe: %s", strerror(errno));
        return -1;
    }
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_addopen(&fa, 0, "/dev/null", O_RDONLY, 0);
    posix_spawn_file_actions_adddup2(&fa, fds[1], 1);
    posix_spawn_file_actions_addopen(&fa, 2, "/dev/null", O_WRONLY, 0);
    posix_spawn_file_actions_addclose(&fa, fds[0]);
    posix_spawn_file_actions_addclose(&fa, fds[1]);
    char *argv[] = {(char *)python, "-c", (char *)PROBE, NULL};
    pid_t pid;
    int rc = posix_spawn(&pid, python, &fa, NULL, argv, environ);
    posix_spawn_file_actions_destroy(&fa);
    close(fds[1]);
    if (rc != 0) {
        close(fds[0]);
        snprintf(why, wcap, "cannot run it: %s", strerror(rc));
        return -1;
    }
    char out[8192];
    size_t len = 0;
    struct timespec t0, t;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    int timed_out = 0;
    for (;;) {
        clock_gettime(CLOCK_MONOTONIC, &t);
        long left_ms = 60000 - ((t.tv_sec - t0.tv_sec) * 1000 + (t.tv_nsec - t0.tv_nsec) / 1000000);
        if (left_ms <= 0) {
            timed_out = 1;
            break;
        }
        struct pollfd pfd = {fds[0], POLLIN, 0};
        int r = poll(&pfd, 1, (int)left_ms);
        if (r < 0 && errno == EINTR) continue;
        if (r <= 0) {
            timed_out = r == 0;
            break;
        }
        ssize_t n = read(fds[0], out + len, sizeof out - 1 - len);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) break;
        len += (size_t)n;
        if (len >= sizeof out - 1) break;
    }
    out[len] = '\0';
    close(fds[0]);
    if (timed_out) kill(pid, SIGKILL);
    int status = 0;
    while (waitpid(pid, &status, 0) < 0 && errno == EINTR) {
    }
    if (timed_out) {
        snprintf(why, wcap, "did not answer within 60 s");
        return -1;
    }
    memset(p, 0, sizeof *p);
    p->major = -1;
    char *save = NULL;
    for (char *line = strtok_r(out, "\n", &save); line; line = strtok_r(NULL, "\n", &save)) {
        if (strncmp(line, "version ", 8) == 0) sscanf(line + 8, "%d %d", &p->major, &p->minor);
        else if (strncmp(line, "abiflags ", 9) == 0) snprintf(p->abiflags, sizeof p->abiflags, "%s", line + 9);
        else if (strncmp(line, "libpython ", 10) == 0) snprintf(p->libpython, sizeof p->libpython, "%s", line + 10);
        else if (strncmp(line, "numpy ", 6) == 0) snprintf(p->numpy, sizeof p->numpy, "%s", line + 6);
    }
    if (p->major < 0 || !p->libpython[0] || !p->numpy[0]) {
        snprintf(why, wcap, "does not run as a CPython 3 interpreter (exit status %d)",
                 WIFEXITED(status) ? WEXITSTATUS(status) : -1);
        return -1;
    }
    if (p->major != PY_MAJOR_VERSION || p->minor != PY_MINOR_VERSION) {
        snprintf(why, wcap, "is Python %d.%d, this FMU's loader needs %d.%d", p->major, p->minor, PY_MAJOR_VERSION,
                 PY_MINOR_VERSION);
        return -1;
    }
    if (strchr(p->abiflags, 'd') || strchr(p->abiflags, 't')) {
        snprintf(why, wcap, "is a debug or free-threaded build (abiflags %s)", p->abiflags);
        return -1;
    }
    if (strcmp(p->libpython, "-") == 0) {
        snprintf(why, wcap, "has no shared libpython%d.%d (a static build)", p->major, p->minor);
        return -1;
    }
    if (strcmp(p->numpy, "ok") != 0) {
        snprintf(why, wcap, "has no usable numpy: %s", p->numpy);
        return -1;
    }
    return 0;
}

/* ---- starting the interpreter ------------------------------------------------------------------------------- */

/* Returns 0 when the interpreter runs; -1 when its libpython could not be loaded (another candidate may be tried);
 * -2 when the libpython is loaded (its symbols are global now) but the interpreter did not start: then no other
 * candidate's libpython may be loaded beside it. */

#define PYSYM(handle, name) ((__typeof__(&name))dlsym(handle, #name))

static int start_python(const char *python, const Probe *p, char *why, size_t wcap) {
    void *lib = dlopen(p->libpython, RTLD_NOW | RTLD_GLOBAL | RTLD_NODELETE);
    if (!lib) {
        snprintf(why, wcap, "cannot load %s: %s", p->libpython, dlerror());
        return -1;
    }
    __typeof__(&Py_IsInitialized) is_init = PYSYM(lib, Py_IsInitialized);
    __typeof__(&PyConfig_InitPythonConfig) init_config = PYSYM(lib, PyConfig_InitPythonConfig);
    __typeof__(&PyConfig_SetBytesString) set_string = PYSYM(lib, PyConfig_SetBytesString);
    __typeof__(&Py_InitializeFromConfig) initialize = PYSYM(lib, Py_InitializeFromConfig);
    __typeof__(&PyConfig_Clear) clear = PYSYM(lib, PyConfig_Clear);
    __typeof__(&PyStatus_Exception) failed = PYSYM(lib, PyStatus_Exception);
    __typeof__(&PyEval_SaveThread) save_thread = PYSYM(lib, PyEval_SaveThread);
    if (!is_init || !init_config || !set_string || !initialize || !clear || !failed || !save_thread) {
        snprintf(why, wcap, "%s lacks the Python initialisation API", p->libpython);
        return -2;
    }
    if (is_init()) return 0;
    PyConfig config;
    init_config(&config);
    config.install_signal_handlers = 0; /* the host owns SIGINT */
    config.parse_argv = 0;
    PyStatus st = set_string(&config, &config.program_name, python);
    if (!failed(st)) st = set_string(&config, &config.executable, python);
    if (!failed(st)) st = initialize(&config);
    clear(&config);
    if (failed(st)) {
        snprintf(why, wcap, "starting the interpreter failed: %s%s%s", st.func ? st.func : "",
                 st.func ? ": " : "", st.err_msg ? st.err_msg : "unknown error");
        return -2;
    }
    save_thread(); /* release the GIL: pythonfmu takes it with PyGILState_Ensure on every call */
    return 0;
}

/* ---- loading pythonfmu's binary ------------------------------------------------------------------------------ */

static void unload_pythonfmu(void) {
    pthread_mutex_lock(&g_lock);
    void *h = g_pythonfmu;
    g_pythonfmu = NULL;
    memset(&g_fwd, 0, sizeof g_fwd);
    pthread_mutex_unlock(&g_lock);
    if (!h) return;
    void (*finalize)(void) = (void (*)(void))dlsym(h, "finalizePythonInterpreter");
    if (finalize) finalize(); /* release pythonfmu's interpreter handle now, once (see the top of this file) */
    dlclose(h);
}

static int load_pythonfmu(const char *dir, const char *stem, char *why, size_t wcap) {
    char path[PATH_MAX];
    snprintf(path, sizeof path, "%s/%s.pythonfmu.so", dir, stem);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!h) {
        snprintf(why, wcap, "cannot load %s: %s", path, dlerror());
        return -1;
    }
    void **slots = (void **)&g_fwd;
    for (size_t i = 0; i < sizeof FORWARD_NAMES / sizeof *FORWARD_NAMES; i++) {
        slots[i] = dlsym(h, FORWARD_NAMES[i]);
        if (!slots[i]) {
            snprintf(why, wcap, "%s does not export %s", path, FORWARD_NAMES[i]);
            memset(&g_fwd, 0, sizeof g_fwd);
            dlclose(h);
            return -1;
        }
    }
    g_pythonfmu = h;
    if (!g_atexit_registered) { /* after pythonfmu registered its static destructor: this one runs first */
        atexit(unload_pythonfmu);
        g_atexit_registered = 1;
    }
    return 0;
}

static int python_running(void) {
    __typeof__(&Py_IsInitialized) is_init = (__typeof__(&Py_IsInitialized))dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    return is_init && is_init();
}

/* Make pythonfmu's binary ready; on failure `msg` says what was tried. Called with g_lock held. */
static int ensure_ready(char *msg, size_t cap) {
    if (g_pythonfmu) return 0;
    char dir[PATH_MAX], stem[256], why[1024];
    if (self_location(dir, sizeof dir, stem, sizeof stem) != 0) {
        snprintf(msg, cap, "cannot locate this FMU's binary folder");
        return -1;
    }
    if (!python_running()) {
        char tried[MSG_MAX] = "";
        char cand[3][PATH_MAX];
        const char *label[3];
        int n = 0;
        const char *env = getenv("HLTST_FMU_PYTHON");
        if (env && *env) {
            snprintf(cand[n], PATH_MAX, "%s", env);
            label[n++] = "HLTST_FMU_PYTHON";
        } else {
            if (recorded_python(dir, cand[n], PATH_MAX) == 0) label[n++] = "the Python that built the FMU";
            if (which_python3(cand[n], PATH_MAX) == 0) label[n++] = "python3 on PATH";
        }
        int ok = -1;
        Probe probe;
        for (int i = 0; i < n && ok != 0 && ok != -2; i++) {
            ok = probe_python(cand[i], &probe, why, sizeof why);
            if (ok == 0) ok = start_python(cand[i], &probe, why, sizeof why);
            if (ok != 0) appendf(tried, sizeof tried, "%s%s %s: %s", tried[0] ? "; " : "", label[i], cand[i], why);
        }
        if (n == 0) snprintf(tried, sizeof tried, "no python3 on PATH and no recorded interpreter");
        if (ok != 0) {
            snprintf(msg, cap,
                     "%s: no usable Python runtime (CPython %d.%d with numpy and a shared libpython). Tried: %s. "
                     "Fix: set HLTST_FMU_PYTHON=/path/to/python (such an interpreter) in the host's environment.",
                     stem, PY_MAJOR_VERSION, PY_MINOR_VERSION, tried);
            return -1;
        }
    }
    if (load_pythonfmu(dir, stem, why, sizeof why) != 0) {
        snprintf(msg, cap, "%s: %s", stem, why);
        return -1;
    }
    return 0;
}

#ifndef HLTST_LOADER_FMI3
/* ---- the FMI 2.0 co-simulation API ----------------------------------------------------------------------------- */

#define EXPORT __attribute__((visibility("default")))

EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                                     fmi2Boolean visible, fmi2Boolean loggingOn) {
    char msg[MSG_MAX];
    msg[0] = '\0';
    pthread_mutex_lock(&g_lock);
    /* Several FMUs (several copies of this loader, each with its own statics) may start Python at once from
     * different threads: serialise that with flock on the host executable, which every copy opens alike
     * (a lock per open file, released when closed or when the process ends; read access is enough). */
    int exe = g_pythonfmu ? -1 : open("/proc/self/exe", O_RDONLY | O_CLOEXEC);
    if (exe >= 0)
        while (flock(exe, LOCK_EX) != 0 && errno == EINTR) {
        }
    int rc = ensure_ready(msg, sizeof msg);
    if (exe >= 0) close(exe);
    fmi2InstantiateTYPE *inst = g_fwd.Instantiate;
    pthread_mutex_unlock(&g_lock);
    if (rc != 0) {
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "", fmi2Error, "error",
                              "%s", msg);
        else
            fprintf(stderr, "%s\n", msg);
        return NULL;
    }
    return inst(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions, visible, loggingOn);
}

#define FWD(name, ...)                          \
    do {                                        \
        if (!g_fwd.name) return fmi2Error;      \
        return g_fwd.name(__VA_ARGS__);         \
    } while (0)

EXPORT void fmi2FreeInstance(fmi2Component c) {
    if (c && g_fwd.FreeInstance) g_fwd.FreeInstance(c);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    FWD(SetDebugLogging, c, on, n, cat);
}
EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real start,
                                      fmi2Boolean stopDef, fmi2Real stop) {
    FWD(SetupExperiment, c, tolDef, tol, start, stopDef, stop);
}
EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) { FWD(EnterInitializationMode, c); }
EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) { FWD(ExitInitializationMode, c); }
EXPORT fmi2Status fmi2Terminate(fmi2Component c) { FWD(Terminate, c); }
EXPORT fmi2Status fmi2Reset(fmi2Component c) { FWD(Reset, c); }
EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    FWD(GetReal, c, vr, n, v);
}
EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    FWD(GetInteger, c, vr, n, v);
}
EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    FWD(GetBoolean, c, vr, n, v);
}
EXPORT fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    FWD(GetString, c, vr, n, v);
}
EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    FWD(SetReal, c, vr, n, v);
}
EXPORT fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]) {
    FWD(SetInteger, c, vr, n, v);
}
EXPORT fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]) {
    FWD(SetBoolean, c, vr, n, v);
}
EXPORT fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]) {
    FWD(SetString, c, vr, n, v);
}
EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { FWD(GetFMUstate, c, s); }
EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { FWD(SetFMUstate, c, s); }
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { FWD(FreeFMUstate, c, s); }
EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size) {
    FWD(SerializedFMUstateSize, c, s, size);
}
EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size) {
    FWD(SerializeFMUstate, c, s, b, size);
}
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate *s) {
    FWD(DeSerializeFMUstate, c, b, size, s);
}
EXPORT fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference u[], size_t nu,
                                               const fmi2ValueReference z[], size_t nz, const fmi2Real dv[],
                                               fmi2Real dz[]) {
    FWD(GetDirectionalDerivative, c, u, nu, z, nz, dv, dz);
}
EXPORT fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                              const fmi2Integer order[], const fmi2Real v[]) {
    FWD(SetRealInputDerivatives, c, vr, n, order, v);
}
EXPORT fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                                               const fmi2Integer order[], fmi2Real v[]) {
    FWD(GetRealOutputDerivatives, c, vr, n, order, v);
}
EXPORT fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior) {
    FWD(DoStep, c, t, h, noSetPrior);
}
EXPORT fmi2Status fmi2CancelStep(fmi2Component c) { FWD(CancelStep, c); }
EXPORT fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { FWD(GetStatus, c, k, v); }
EXPORT fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) {
    FWD(GetRealStatus, c, k, v);
}
EXPORT fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) {
    FWD(GetIntegerStatus, c, k, v);
}
EXPORT fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) {
    FWD(GetBooleanStatus, c, k, v);
}
EXPORT fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) {
    FWD(GetStringStatus, c, k, v);
}
#endif /* HLTST_LOADER_FMI3 */
