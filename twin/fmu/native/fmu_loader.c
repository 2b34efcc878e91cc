/* The native loader that is each FMU's binaries/linux64/<modelIdentifier>.so (issue 12) and, cross-compiled with
 * MinGW-w64, its binaries/win64/<modelIdentifier>.dll (issue 23; the Windows half is fmu_loader_win32.c).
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
 * FMU states: the host gets a State of this loader (registered here) that wraps pythonfmu's state and names the GUID
 * of the instance it was taken from; fmi2DeSerializeFMUstate checks the header line of the bytes (magic, format,
 * GUID, length, CRC-32; written by hltst_fmu_base.encode_state) before Python sees them. So a state of another
 * FMU or build, damaged bytes, or a pointer this binary did not hand out give fmi2Error and a logged message.
 * The registry and the checks are shared with the FMI 3.0 variant (fmu_loader3.c: the instantiation token in place
 * of the GUID, fmi3Error and the host's logMessage).
 *
 * Python.h is included for the PyConfig layout only: every Python function is called through dlsym, so this
 * library has no undefined Python symbol and loads in an empty environment.
 */
#ifdef _WIN32
/* win64 (cross-compiled with MinGW-w64): no Python.h (the build machine's headers describe another platform);
 * the Python version this loader accepts comes from the build (-DHLTST_PY_MAJOR/MINOR), the few Python functions
 * it calls are declared below and resolved with GetProcAddress. */
#define WIN32_LEAN_AND_MEAN
#include <windows.h>

#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <wchar.h>

#define PY_MAJOR_VERSION HLTST_PY_MAJOR
#define PY_MINOR_VERSION HLTST_PY_MINOR
#ifndef PATH_MAX
#define PATH_MAX 4096
#endif
typedef SRWLOCK lock_t;
#define LOCK_INIT SRWLOCK_INIT
#define lock(m) AcquireSRWLockExclusive(m)
#define unlock(m) ReleaseSRWLockExclusive(m)
#else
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
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

extern char **environ;

typedef pthread_mutex_t lock_t;
#define LOCK_INIT PTHREAD_MUTEX_INITIALIZER
#define lock(m) pthread_mutex_lock(m)
#define unlock(m) pthread_mutex_unlock(m)
#endif

#ifdef HLTST_LOADER_FMI3 /* fmu_loader3.c: the same loader for FMI 3.0 FMUs */
#include "fmu_loader_fmi3.h"
#else
#include "fmi2Functions.h"
#endif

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

static lock_t g_lock = LOCK_INIT;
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

typedef struct {
    char path[PATH_MAX];
    const char *label;
    char arg[16]; /* the py launcher's version option (Windows), else empty */
} Cand;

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

#ifndef _WIN32
/* ---- POSIX: where this library is, which interpreters to try, probing and starting one ---------------- */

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

/* PATH's candidates after $HLTST_FMU_PYTHON and the recorded interpreter: python3. */
static int path_candidates(Cand *cand, int n) {
    if (which_python3(cand[n].path, sizeof cand[n].path) == 0) {
        cand[n].arg[0] = '\0';
        cand[n++].label = "python3 on PATH";
    }
    return n;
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
static int probe_python(const Cand *cand, Probe *p, char *why, size_t wcap) {
    const char *python = cand->path;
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

static int start_python(const Cand *cand, const Probe *p, char *why, size_t wcap) {
    const char *python = cand->path;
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
    lock(&g_lock);
    void *h = g_pythonfmu;
    g_pythonfmu = NULL;
    memset(&g_fwd, 0, sizeof g_fwd);
    unlock(&g_lock);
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

/* Several FMUs (several copies of this loader, each with its own statics) may start Python at once from different
 * threads: serialise that with flock on the host executable, which every copy opens alike (a lock per open file,
 * released when closed or when the process ends; read access is enough). */
static int host_lock(void) {
    int exe = open("/proc/self/exe", O_RDONLY | O_CLOEXEC);
    if (exe >= 0)
        while (flock(exe, LOCK_EX) != 0 && errno == EINTR) {
        }
    return exe;
}

static void host_unlock(int exe) {
    if (exe >= 0) close(exe);
}

#define HOST_LOCK_T int
#define HOST_LOCK_NONE (-1)
#define FIX_HINT "HLTST_FMU_PYTHON=/path/to/python"
#define LIB_NAME "a shared libpython"
#else
#include "fmu_loader_win32.c"
#endif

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
        Cand cand[5];
        memset(cand, 0, sizeof cand);
        int n = 0;
        const char *env = getenv("HLTST_FMU_PYTHON");
        if (env && *env) {
            snprintf(cand[n].path, PATH_MAX, "%s", env);
            cand[n++].label = "HLTST_FMU_PYTHON";
        } else {
            if (recorded_python(dir, cand[n].path, PATH_MAX) == 0) cand[n++].label = "the Python that built the FMU";
            n = path_candidates(cand, n);
        }
        int ok = -1;
        static Probe probe; /* large on Windows (sys.path); g_lock is held */
        for (int i = 0; i < n && ok != 0 && ok != -2; i++) {
            ok = probe_python(&cand[i], &probe, why, sizeof why);
            if (ok == 0) ok = start_python(&cand[i], &probe, why, sizeof why);
            if (ok != 0)
                appendf(tried, sizeof tried, "%s%s %s%s%s: %s", tried[0] ? "; " : "", cand[i].label, cand[i].path,
                        cand[i].arg[0] ? " " : "", cand[i].arg, why);
        }
        if (n == 0) snprintf(tried, sizeof tried, "no python3 on PATH and no recorded interpreter");
        if (ok != 0) {
            snprintf(msg, cap,
                     "%s: no usable Python runtime (CPython %d.%d with numpy and " LIB_NAME "). Tried: %s. "
                     "Fix: set " FIX_HINT " (such an interpreter) in the host's environment.",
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

/* ---- instances and FMU states (both FMI versions: the types below name the variant's) ------------------------- */

#ifdef HLTST_LOADER_FMI3
typedef fmi3Instance comp_t;
typedef fmi3ValueReference vr_t;
typedef fmi3FMUState fmustate_t;
typedef fmi3Status status_t;
typedef fmi3LogMessageCallback logger_t;
typedef fmi3InstanceEnvironment env_t;
#define ST_OK fmi3OK
#define ST_WARNING fmi3Warning
#define ST_ERROR fmi3Error
#else
typedef fmi2Component comp_t;
typedef fmi2ValueReference vr_t;
typedef fmi2FMUstate fmustate_t;
typedef fmi2Status status_t;
typedef fmi2CallbackLogger logger_t;
typedef fmi2ComponentEnvironment env_t;
#define ST_OK fmi2OK
#define ST_WARNING fmi2Warning
#define ST_ERROR fmi2Error
#endif

/* The host's handle of an instance (its fmi2Component / fmi3Instance): pythonfmu's instance `c`, what the state
 * functions need (its GUID / instantiation token: a state names the one it was taken with; the host's logger,
 * copied at instantiation) and the values it was last given and read (see "values one at a time" below). */
typedef struct Instance {
    struct Instance *next;
    comp_t c;
    char guid[128];
    char name[128];
    logger_t logger;
    env_t env;
    /* values one at a time */
    int cache_on;             /* HLTST_FMU_VALUE_CACHE is not "0" (read at instantiation) */
    int stats;                /* HLTST_FMU_CALL_STATS is set: the counts below go to stderr at fmi2FreeInstance */
    int depth;                /* forwarded calls in progress: a call made from inside one bypasses the cache */
    int stepping;             /* in Step Mode: a Set of accepted value references is buffered */
    int step_after_init;      /* FMI 3.0: ExitInitializationMode enters Step Mode (co-simulation, no event mode) */
    uint64_t epoch;           /* incremented by every call that may change a value (starts at 1) */
    size_t cap;               /* the per-reference slots below cover value references 0 .. cap - 1 */
    double *value;            /* value[r]: read from Python in epoch valid[r] */
    uint64_t *valid;
    uint64_t *asked;          /* asked[r] == epoch: the host read r in this epoch (it is in `record`) */
    uint64_t *planned;        /* planned[r] == plan_id: r is in `plan` */
    unsigned char *accepted;  /* a forwarded Set of r returned OK */
    vr_t *record;             /* the references the host read in this epoch, once each */
    size_t nrecord, record_cap;
    unsigned reads;           /* the host's reads (Get calls) in this epoch */
    vr_t *plan;               /* the references read in the last epoch with reads: read at once at the first miss */
    double *plan_v;
    size_t nplan, plan_cap, plan_v_cap;
    uint64_t plan_id;
    int plan_read;            /* the plan was read in this epoch */
    vr_t *set_vr;             /* buffered Sets, in the host's order */
    double *set_v;
    size_t nset, set_cap;
    unsigned long long n_get, n_get_python, n_set, n_set_python, n_flush, n_other;
} Instance;

typedef struct State {
    struct State *next;
    char guid[128];
    fmustate_t inner; /* pythonfmu's (pythonfmu3's) state */
} State;

static lock_t g_reg_lock = LOCK_INIT;
static Instance *g_instances = NULL;
static State *g_states = NULL;

/* The serialised state's header line, written by hltst_fmu_base.encode_state:
 *   HLTST-FMU-STATE <format> <guid> <payload length> <crc32 of the payload, 8 hex digits>\n<JSON payload> */
#define STATE_MAGIC "HLTST-FMU-STATE"
#define STATE_FORMAT 1

static int env_flag(const char *name, int dflt) {
    const char *v = getenv(name);
    if (!v || !*v) return dflt;
    return strcmp(v, "0") != 0;
}

/* The host's handle of pythonfmu's instance `c`, registered; NULL when out of memory. */
static Instance *remember_instance(comp_t c, const char *name, const char *guid, logger_t logger, env_t env) {
    Instance *in = calloc(1, sizeof *in);
    if (!in) return NULL;
    in->c = c;
    snprintf(in->guid, sizeof in->guid, "%s", guid ? guid : "");
    for (char *p = in->guid; *p; p++)
        if (*p == ' ' || *p == '\t' || *p == '\n' || *p == '\r') *p = '_'; /* as the Python side writes it */
    snprintf(in->name, sizeof in->name, "%s", name ? name : "");
    in->logger = logger;
    in->env = env;
    in->cache_on = env_flag("HLTST_FMU_VALUE_CACHE", 1);
    in->stats = env_flag("HLTST_FMU_CALL_STATS", 0);
    in->epoch = 1;
    in->plan_id = 1;
    lock(&g_reg_lock);
    in->next = g_instances;
    g_instances = in;
    unlock(&g_reg_lock);
    return in;
}

static void forget_instance(Instance *gone) {
    lock(&g_reg_lock);
    for (Instance **p = &g_instances; *p; p = &(*p)->next)
        if (*p == gone) {
            *p = gone->next;
            break;
        }
    unlock(&g_reg_lock);
    free(gone->value);
    free(gone->valid);
    free(gone->asked);
    free(gone->planned);
    free(gone->accepted);
    free(gone->record);
    free(gone->plan);
    free(gone->plan_v);
    free(gone->set_vr);
    free(gone->set_v);
    free(gone);
}

/* The Instance behind a host's handle, or NULL when this binary did not hand it out (used by the state functions,
 * which refuse a foreign handle with an error; the other functions trust the host, as pythonfmu does). */
static Instance *registered_instance(void *handle) {
    Instance *found = NULL;
    lock(&g_reg_lock);
    for (Instance *in = g_instances; in && !found; in = in->next)
        if ((void *)in == handle) found = in;
    unlock(&g_reg_lock);
    return found;
}

static status_t refuse(const Instance *in, const char *fmt, ...) {
    char msg[MSG_MAX];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(msg, sizeof msg, fmt, ap);
    va_end(ap);
#ifdef HLTST_LOADER_FMI3
    /* FMI 3.0's logMessage takes the message as is (no format) and no instance name: it leads the message */
    char full[MSG_MAX + 160];
    snprintf(full, sizeof full, "%s: %s", in->name, msg);
    if (in->logger) in->logger(in->env, fmi3Error, "logStatusError", full);
    else fprintf(stderr, "%s\n", full);
#else
    /* the message is the logger's format (hosts that print it unformatted, like fmpy's, show it as is): every
     * '%' doubled */
    char esc[2 * MSG_MAX + 256];
    size_t k = 0;
    for (const char *p = in->name; *p && k < sizeof esc - 8; p++) {
        if (*p == '%') esc[k++] = '%';
        esc[k++] = *p;
    }
    esc[k++] = ':';
    esc[k++] = ' ';
    for (const char *p = msg; *p && k < sizeof esc - 4; p++) {
        if (*p == '%') esc[k++] = '%';
        esc[k++] = *p;
    }
    esc[k] = '\0';
    if (in->logger) in->logger(in->env, in->name, fmi2Error, "error", esc);
    else fprintf(stderr, "%s: %s\n", in->name, msg);
#endif
    return ST_ERROR;
}

static fmustate_t wrap_state(fmustate_t inner, const char *guid) {
    State *w = calloc(1, sizeof *w);
    if (!w) return NULL;
    w->inner = inner;
    snprintf(w->guid, sizeof w->guid, "%s", guid);
    lock(&g_reg_lock);
    w->next = g_states;
    g_states = w;
    unlock(&g_reg_lock);
    return (fmustate_t)w;
}

/* The State behind a host's pointer, or NULL when this binary did not hand it out (never dereferenced then). */
static State *registered_state(fmustate_t s) {
    State *found = NULL;
    lock(&g_reg_lock);
    for (State *w = g_states; w && !found; w = w->next)
        if ((fmustate_t)w == s) found = w;
    unlock(&g_reg_lock);
    return found;
}

static State *unregister_state(fmustate_t s) {
    State *found = NULL;
    lock(&g_reg_lock);
    for (State **p = &g_states; *p; p = &(*p)->next)
        if ((fmustate_t)*p == s) {
            found = *p;
            *p = found->next;
            break;
        }
    unlock(&g_reg_lock);
    return found;
}

static unsigned long crc32_of(const unsigned char *p, size_t n) {
    unsigned long crc = 0xFFFFFFFFul;
    for (size_t i = 0; i < n; i++) {
        crc ^= p[i];
        for (int k = 0; k < 8; k++) crc = (crc >> 1) ^ (0xEDB88320ul & (0ul - (crc & 1ul)));
    }
    return crc ^ 0xFFFFFFFFul;
}

/* 0 when `b` is a serialised state of this build (header, format, GUID, length and CRC-32); else -1 and why. */
static int check_state_bytes(const char *guid, const void *bytes, size_t n, char *why, size_t cap) {
    const char *b = bytes;
    if (!b) {
        snprintf(why, cap, "no bytes");
        return -1;
    }
    size_t head = 0;
    while (head < n && head < 512 && b[head] != '\n') head++;
    char line[513];
    if (head >= n || head >= 512 || strncmp(b, STATE_MAGIC " ", sizeof STATE_MAGIC) != 0) {
        snprintf(why, cap, "not a state of an hltst-twin FMU (%zu bytes without the '" STATE_MAGIC "' header line)",
                 n);
        return -1;
    }
    memcpy(line, b, head);
    line[head] = '\0';
    int format = -1;
    char their[129] = "";
    unsigned long long length = 0;
    unsigned long crc = 0;
    if (sscanf(line + sizeof STATE_MAGIC, "%d %128s %llu %lx", &format, their, &length, &crc) != 4) {
        snprintf(why, cap, "malformed header line of the state");
        return -1;
    }
    if (format != STATE_FORMAT) {
        snprintf(why, cap, "state format %d, this FMU reads format %d", format, STATE_FORMAT);
        return -1;
    }
    if (strcmp(their, guid) != 0) {
        snprintf(why, cap, "state of another FMU or build: its GUID is %s, this instance's is %s", their, guid);
        return -1;
    }
    size_t payload = n - head - 1;
    if (length != payload || crc32_of((const unsigned char *)b + head + 1, payload) != crc) {
        snprintf(why, cap, "the state is truncated or corrupted (%zu payload bytes, the header says %llu; or its "
                           "CRC-32 differs)", payload, length);
        return -1;
    }
    return 0;
}

/* ---- values one at a time (both FMI versions) --------------------------------------------------------------
 *
 * Every call into pythonfmu costs the same ~1.3 µs whether it carries one value or forty (the GIL, a Python list
 * each way, a method call, its log buffer), and many hosts pass one value per call: the FMU Manipulation
 * Toolbox's container, per link, so that HLTST.fmu made 58 such calls per step where our master makes 18. The
 * loader therefore keeps, per instance:
 *
 * - a read cache of the Real (Float64) values. Every call other than a value Get (fmi2GetReal/Integer/Boolean/
 *   String; FMI 3.0: fmi3GetFloat32 ... fmi3GetBinary) ends the epoch (`values_changed`): DoStep, every Set,
 *   Enter/ExitInitializationMode, SetupExperiment, Terminate, Reset, CancelStep, the state calls, and every
 *   other (before and after it runs, so that a host's call from inside it, a callback's, is never served from a
 *   value read before). Within an epoch a value read from Python is served again from the cache, bit for bit;
 *   the first Get that misses reads, in one call, the references the host read in the last epoch that had reads
 *   (the "plan"), when they include every reference asked for and are more than those. A host that reads its
 *   values in one call per step (our master, fmpy) thus makes exactly the calls it makes without the cache; the
 *   container, which reads an instance's outputs one by one after its DoStep, makes one read per instance and
 *   step. A reference is planned only after a Get of it returned fmi2OK; a read of the plan that does not return
 *   OK is not used: the host's own request is then passed on as it came, with its own status.
 * - buffered Sets: in Step Mode (after ExitInitializationMode, FMI 3.0 also EnterStepMode, until Terminate,
 *   Reset or any status above Warning) a SetReal (SetFloat64) whose every reference was already accepted by a
 *   forwarded Set of this instance (status OK) is kept, and every other call first passes the kept values on, in
 *   the host's order, in one Set. Any other Set (a reference not accepted before: an unknown one, or the first of
 *   a kind) is passed on at once, so its error comes at that call. The slaves' set_real / set_float64
 *   (hltst_fmu_base.py, hltst_fmu3_base.py) store any double into a Real variable in any mode (pythonfmu's C++
 *   checks neither), so a value the loader has kept is one Python accepts: what can still fail is the transfer
 *   itself (Python out of memory). Then the call that passes the values on returns that status, does not run,
 *   and the host's logger gets a message saying which Set it was. FMI leaves where an FMU keeps an input between
 *   its Set and the next DoStep to the FMU: this buffer is that storage, a Get after a Set reads the set value,
 *   and a state taken after a Set contains it.
 *
 * The cache is per instance (an instance is used by one thread at a time; several live in one process), covers
 * value references below VR_SLOTS (our FMUs' are dense from 0; a larger one is passed on as it comes) and scalar
 * variables only (FMI 3.0: a call with nValues != nValueReferences is passed on). HLTST_FMU_VALUE_CACHE=0 in the
 * environment at instantiation turns it off for that instance (every call passed on as it comes);
 * HLTST_FMU_CALL_STATS=1 prints the instance's counts at FreeInstance to stderr (one line: calls from the host,
 * calls into Python). */

#define VR_SLOTS 65536u
#define SET_BUFFER_MAX 4096u /* values kept at most: more are passed on first */

static status_t worse(status_t a, status_t b) { return a > b ? a : b; }

/* Slots for value references 0 .. r; -1 (nothing changed) when r is beyond VR_SLOTS or memory is short. */
static int ensure_slots(Instance *in, vr_t r) {
    if ((size_t)r < in->cap) return 0;
    if (r >= VR_SLOTS) return -1;
    size_t cap = in->cap ? in->cap : 64;
    while (cap <= (size_t)r) cap *= 2;
    if (cap > VR_SLOTS) cap = VR_SLOTS;
    double *value = calloc(cap, sizeof *value);
    uint64_t *valid = calloc(cap, sizeof *valid), *asked = calloc(cap, sizeof *asked);
    uint64_t *planned = calloc(cap, sizeof *planned);
    unsigned char *accepted = calloc(cap, 1);
    if (!value || !valid || !asked || !planned || !accepted) {
        free(value);
        free(valid);
        free(asked);
        free(planned);
        free(accepted);
        return -1;
    }
    if (in->cap) {
        memcpy(value, in->value, in->cap * sizeof *value);
        memcpy(valid, in->valid, in->cap * sizeof *valid);
        memcpy(asked, in->asked, in->cap * sizeof *asked);
        memcpy(planned, in->planned, in->cap * sizeof *planned);
        memcpy(accepted, in->accepted, in->cap);
    }
    free(in->value);
    free(in->valid);
    free(in->asked);
    free(in->planned);
    free(in->accepted);
    in->value = value;
    in->valid = valid;
    in->asked = asked;
    in->planned = planned;
    in->accepted = accepted;
    in->cap = cap;
    return 0;
}

/* Room for `n` more references in the record of this epoch; -1 when memory is short (nothing changed). */
static int reserve_record(Instance *in, size_t n) {
    if (in->nrecord + n <= in->record_cap) return 0;
    size_t c = in->record_cap ? in->record_cap : 16;
    while (c < in->nrecord + n) c *= 2;
    vr_t *r = realloc(in->record, c * sizeof *r);
    if (!r) return -1;
    in->record = r;
    in->record_cap = c;
    return 0;
}

/* The end of a reading epoch: what the host read in it (if anything) becomes the plan of the next one. */
static void values_changed(Instance *in) {
    if (in->reads) {
        vr_t *t = in->plan;
        size_t tc = in->plan_cap;
        in->plan = in->record;
        in->plan_cap = in->record_cap;
        in->nplan = in->nrecord;
        in->record = t;
        in->record_cap = tc;
        in->nrecord = 0;
        in->reads = 0;
        in->plan_id++;
        for (size_t i = 0; i < in->nplan; i++) in->planned[in->plan[i]] = in->plan_id;
        if (in->nplan > in->plan_v_cap) {
            double *v = realloc(in->plan_v, in->plan_cap * sizeof *v);
            if (v) {
                in->plan_v = v;
                in->plan_v_cap = in->plan_cap;
            } else {
                in->nplan = 0; /* no room to read it: no plan */
            }
        }
    }
    in->epoch++;
    in->plan_read = 0;
}

static status_t fwd_get_reals(Instance *in, const vr_t vr[], size_t n, double v[]) {
    in->n_get_python++;
    in->depth++;
#ifdef HLTST_LOADER_FMI3
    status_t st = g_fwd.GetFloat64(in->c, vr, n, v, n);
#else
    status_t st = g_fwd.GetReal(in->c, vr, n, v);
#endif
    in->depth--;
    return st;
}

static status_t fwd_set_reals(Instance *in, const vr_t vr[], size_t n, const double v[]) {
    in->depth++;
#ifdef HLTST_LOADER_FMI3
    status_t st = g_fwd.SetFloat64(in->c, vr, n, v, n);
#else
    status_t st = g_fwd.SetReal(in->c, vr, n, v);
#endif
    in->depth--;
    return st;
}

#ifdef HLTST_LOADER_FMI3
#define SET_REAL_NAME "fmi3SetFloat64"
#else
#define SET_REAL_NAME "fmi2SetReal"
#endif

/* Pass the buffered Sets on (one call); its status. */
static status_t flush_sets(Instance *in) {
    size_t n = in->nset;
    in->nset = 0;
    in->n_flush++;
    status_t st = fwd_set_reals(in, in->set_vr, n, in->set_v);
    values_changed(in);
    if (st > ST_WARNING) {
        in->stepping = 0;
        refuse(in, SET_REAL_NAME " of %zu value(s) since the last other call (kept by the loader, passed on now) "
                   "returned status %d: this call did not run", n, (int)st);
    }
    return st;
}

/* Before a call other than a Get: the buffered Sets passed on (a status above Warning: the call must not run and
 * returns it; else it runs, and after_call follows), the epoch ended, the call counted. */
static status_t before_call(Instance *in) {
    in->n_other++;
    status_t st = in->nset ? flush_sets(in) : ST_OK;
    values_changed(in);
    if (st <= ST_WARNING) in->depth++;
    return st;
}

/* After it: the epoch ended again (values may have changed while it ran); Step Mode left on an error. */
static status_t after_call(Instance *in, status_t st, status_t pre) {
    in->depth--;
    values_changed(in);
    if (st > ST_WARNING) in->stepping = 0;
    return worse(st, pre);
}

/* Before a value Get of another type: only the buffered Sets passed on (the cache stays valid). */
static status_t before_read(Instance *in) { return in->nset ? flush_sets(in) : ST_OK; }

static status_t get_reals(Instance *in, const vr_t vr[], size_t n, double v[]) {
    in->n_get++;
    status_t st = in->nset ? flush_sets(in) : ST_OK;
    if (st > ST_WARNING) return st;
    if (!in->cache_on || in->depth) return worse(st, fwd_get_reals(in, vr, n, v));
    uint64_t e = in->epoch;
    int hit = 1, planned = !in->plan_read && in->nplan > n;
    for (size_t i = 0; i < n; i++) {
        vr_t r = vr[i];
        if ((size_t)r >= in->cap) {
            hit = planned = 0;
            break;
        }
        if (in->valid[r] != e) hit = 0;
        if (in->planned[r] != in->plan_id) planned = 0;
    }
    status_t got = ST_OK;
    if (!hit && planned) {
        in->plan_read = 1;
        if (fwd_get_reals(in, in->plan, in->nplan, in->plan_v) == ST_OK) {
            for (size_t j = 0; j < in->nplan; j++) {
                in->value[in->plan[j]] = in->plan_v[j];
                in->valid[in->plan[j]] = e;
            }
            hit = 1;
        }
    }
    if (hit) {
        for (size_t i = 0; i < n; i++) v[i] = in->value[vr[i]];
    } else {
        got = fwd_get_reals(in, vr, n, v);
        if (got != ST_OK) return worse(st, got); /* nothing kept or planned from a read that did not succeed */
        vr_t top = 0;
        for (size_t i = 0; i < n; i++)
            if (vr[i] > top) top = vr[i];
        if (n && ensure_slots(in, top) != 0) return st; /* beyond the slots: served, not kept */
        for (size_t i = 0; i < n; i++) {
            in->value[vr[i]] = v[i];
            in->valid[vr[i]] = e;
        }
    }
    /* what the host read in this epoch: the plan of the next */
    in->reads++;
    if (reserve_record(in, n) == 0) {
        for (size_t i = 0; i < n; i++)
            if (in->asked[vr[i]] != e) {
                in->asked[vr[i]] = e;
                in->record[in->nrecord++] = vr[i];
            }
    }
    return st;
}

/* Room for `n` more buffered Sets (both arrays); -1 when memory is short (nothing changed). */
static int reserve_sets(Instance *in, size_t n) {
    if (in->nset + n <= in->set_cap) return 0;
    size_t c = in->set_cap ? in->set_cap : 16;
    while (c < in->nset + n) c *= 2;
    vr_t *r = realloc(in->set_vr, c * sizeof *r);
    if (!r) return -1;
    in->set_vr = r;
    double *x = realloc(in->set_v, c * sizeof *x);
    if (!x) return -1; /* set_vr is larger than set_cap says: harmless */
    in->set_v = x;
    in->set_cap = c;
    return 0;
}

static status_t set_reals(Instance *in, const vr_t vr[], size_t n, const double v[]) {
    in->n_set++;
    if (in->cache_on && in->stepping && !in->depth && n <= SET_BUFFER_MAX) {
        size_t i = 0;
        while (i < n && (size_t)vr[i] < in->cap && in->accepted[vr[i]]) i++;
        if (i == n && in->nset + n > SET_BUFFER_MAX) { /* a host that only sets: passed on every so often */
            status_t st = flush_sets(in);
            if (st > ST_WARNING) return st;
        }
        if (i == n && reserve_sets(in, n) == 0) {
            memcpy(in->set_vr + in->nset, vr, n * sizeof *vr);
            memcpy(in->set_v + in->nset, v, n * sizeof *v);
            in->nset += n;
            values_changed(in);
            return ST_OK;
        }
    }
    status_t pre = in->nset ? flush_sets(in) : ST_OK;
    if (pre > ST_WARNING) return pre;
    values_changed(in);
    in->n_set_python++;
    status_t st = fwd_set_reals(in, vr, n, v);
    values_changed(in);
    if (st > ST_WARNING) in->stepping = 0;
    if (st == ST_OK && in->cache_on && n) {
        vr_t top = 0;
        for (size_t i = 0; i < n; i++)
            if (vr[i] > top) top = vr[i];
        if (ensure_slots(in, top) == 0)
            for (size_t i = 0; i < n; i++) in->accepted[vr[i]] = 1;
    }
    return worse(st, pre);
}

static void print_stats(const Instance *in) {
    if (!in->stats) return;
    fprintf(stderr, "HLTST_FMU_CALL_STATS instance=%s cache=%d get=%llu get_python=%llu set=%llu set_python=%llu "
                    "flush=%llu other=%llu\n", in->name, in->cache_on, in->n_get, in->n_get_python, in->n_set,
            in->n_set_python, in->n_flush, in->n_other);
    fflush(stderr);
}

#ifndef HLTST_LOADER_FMI3
/* ---- the FMI 2.0 co-simulation API ----------------------------------------------------------------------------- */

#ifdef _WIN32
#define EXPORT __declspec(dllexport)
#else
#define EXPORT __attribute__((visibility("default")))
#endif

EXPORT const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

EXPORT const char *fmi2GetVersion(void) { return fmi2Version; }

EXPORT fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                                     fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                                     fmi2Boolean visible, fmi2Boolean loggingOn) {
    char msg[MSG_MAX];
    msg[0] = '\0';
    lock(&g_lock);
    /* several FMUs (several copies of this loader) may start Python at once from different threads */
    int first = g_pythonfmu == NULL;
    HOST_LOCK_T held = first ? host_lock() : HOST_LOCK_NONE;
    int rc = ensure_ready(msg, sizeof msg);
    if (first) host_unlock(held);
    fmi2InstantiateTYPE *inst = g_fwd.Instantiate;
    unlock(&g_lock);
    if (rc != 0) {
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "", fmi2Error, "error",
                              "%s", msg);
        else
            fprintf(stderr, "%s\n", msg);
        return NULL;
    }
    fmi2Component c = inst(instanceName, fmuType, fmuGUID, fmuResourceLocation, functions, visible, loggingOn);
    if (!c) return NULL;
    Instance *in = remember_instance(c, instanceName, fmuGUID, functions ? functions->logger : NULL,
                                     functions ? functions->componentEnvironment : NULL);
    if (!in) {
        g_fwd.FreeInstance(c);
        if (functions && functions->logger)
            functions->logger(functions->componentEnvironment, instanceName ? instanceName : "", fmi2Error, "error",
                              "fmi2Instantiate: out of memory");
        return NULL;
    }
    return (fmi2Component)in;
}

/* Every call but a value Get: the buffered Sets passed on first, the read cache's epoch ended before and after. */
#define FWD(name, c, ...)                                               \
    do {                                                                \
        Instance *in_ = (Instance *)(c);                                \
        if (!in_ || !g_fwd.name) return fmi2Error;                      \
        fmi2Status pre_ = before_call(in_);                             \
        if (pre_ > fmi2Warning) return pre_;                            \
        fmi2Status st_ = g_fwd.name(in_->c, ##__VA_ARGS__);             \
        return after_call(in_, st_, pre_);                              \
    } while (0)

/* A value Get of another type than Real: the buffered Sets passed on first; the cache stays valid. */
#define FWD_READ(name, c, ...)                                          \
    do {                                                                \
        Instance *in_ = (Instance *)(c);                                \
        if (!in_ || !g_fwd.name) return fmi2Error;                      \
        fmi2Status pre_ = before_read(in_);                             \
        if (pre_ > fmi2Warning) return pre_;                            \
        in_->depth++;                                                   \
        fmi2Status st_ = g_fwd.name(in_->c, ##__VA_ARGS__);             \
        in_->depth--;                                                   \
        return worse(st_, pre_);                                        \
    } while (0)

EXPORT void fmi2FreeInstance(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (!in) return;
    print_stats(in);
    comp_t inner = in->c;
    forget_instance(in); /* buffered Sets are dropped: nothing can read them any more */
    if (inner && g_fwd.FreeInstance) g_fwd.FreeInstance(inner);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    FWD(SetDebugLogging, c, on, n, cat);
}
EXPORT fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real start,
                                      fmi2Boolean stopDef, fmi2Real stop) {
    FWD(SetupExperiment, c, tolDef, tol, start, stopDef, stop);
}
EXPORT fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    if (c) ((Instance *)c)->stepping = 0;
    FWD(EnterInitializationMode, c);
}
EXPORT fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Instance *in = (Instance *)c;
    if (!in || !g_fwd.ExitInitializationMode) return fmi2Error;
    fmi2Status pre = before_call(in);
    if (pre > fmi2Warning) return pre;
    fmi2Status st = after_call(in, g_fwd.ExitInitializationMode(in->c), pre);
    in->stepping = st <= fmi2Warning; /* Step Mode (slaveInitialized) */
    return st;
}
EXPORT fmi2Status fmi2Terminate(fmi2Component c) {
    if (c) ((Instance *)c)->stepping = 0;
    FWD(Terminate, c);
}
EXPORT fmi2Status fmi2Reset(fmi2Component c) {
    if (c) ((Instance *)c)->stepping = 0;
    FWD(Reset, c);
}
EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    if (!c || !g_fwd.GetReal) return fmi2Error;
    return get_reals((Instance *)c, vr, n, v);
}
EXPORT fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]) {
    FWD_READ(GetInteger, c, vr, n, v);
}
EXPORT fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    FWD_READ(GetBoolean, c, vr, n, v);
}
EXPORT fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]) {
    FWD_READ(GetString, c, vr, n, v);
}
EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    if (!c || !g_fwd.SetReal) return fmi2Error;
    return set_reals((Instance *)c, vr, n, v);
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
/* FMU states: pythonfmu's fmi2FMUstate is a Python object; the host gets a State (registered here) that wraps
 * it and names the instance's GUID, so a state pointer that this binary did not hand out, or one of another
 * build, is refused with fmi2Error and a message instead of being passed to Python as an object. Each of these
 * calls passes the buffered Sets on first and ends the read cache's epoch, as every other call does. */
static fmi2Status get_fmu_state(Instance *me, fmi2FMUstate *s) {
    State *w = NULL;
    if (*s) {   /* FMI 2.0: a non-NULL *s is a state to overwrite */
        w = registered_state(*s);
        if (!w) return refuse(me, "fmi2GetFMUstate: the state to overwrite was not created by this FMU");
    }
    fmi2FMUstate inner = NULL;
    fmi2Status st = g_fwd.GetFMUstate(me->c, &inner);
    if (st > fmi2Warning || !inner) return st > fmi2Warning ? st : fmi2Error;
    if (w) {
        fmi2FMUstate old = w->inner;
        w->inner = inner;
        snprintf(w->guid, sizeof w->guid, "%s", me->guid);
        if (old) g_fwd.FreeFMUstate(me->c, &old);
    } else if (!(*s = wrap_state(inner, me->guid))) {
        g_fwd.FreeFMUstate(me->c, &inner);
        return refuse(me, "fmi2GetFMUstate: out of memory");
    }
    return st;
}
static fmi2Status set_fmu_state(Instance *me, fmi2FMUstate s) {
    State *w = registered_state(s);
    if (!w) return refuse(me, "fmi2SetFMUstate: not a state of this FMU (it was not created by this FMU's "
                              "fmi2GetFMUstate or fmi2DeSerializeFMUstate)");
    if (strcmp(w->guid, me->guid) != 0)
        return refuse(me, "fmi2SetFMUstate: state of another build: its GUID is %s, this instance's is %s", w->guid,
                      me->guid);
    return g_fwd.SetFMUstate(me->c, w->inner);
}
static fmi2Status free_fmu_state(Instance *me, fmi2FMUstate *s) {
    State *w = unregister_state(*s);
    if (!w) return refuse(me, "fmi2FreeFMUstate: not a state of this FMU");
    fmi2Status st = w->inner ? g_fwd.FreeFMUstate(me->c, &w->inner) : fmi2OK;
    free(w);
    *s = NULL;
    return st;
}
static fmi2Status state_size(Instance *me, fmi2FMUstate s, size_t *size) {
    State *w = registered_state(s);
    if (!w) return refuse(me, "fmi2SerializedFMUstateSize: not a state of this FMU");
    return g_fwd.SerializedFMUstateSize(me->c, w->inner, size);
}
static fmi2Status serialize_state(Instance *me, fmi2FMUstate s, fmi2Byte b[], size_t size) {
    State *w = registered_state(s);
    if (!w) return refuse(me, "fmi2SerializeFMUstate: not a state of this FMU");
    return g_fwd.SerializeFMUstate(me->c, w->inner, b, size);
}
static fmi2Status deserialize_state(Instance *me, const fmi2Byte b[], size_t size, fmi2FMUstate *s) {
    char why[512];
    if (check_state_bytes(me->guid, b, size, why, sizeof why) != 0)
        return refuse(me, "fmi2DeSerializeFMUstate: %s", why);
    fmi2FMUstate inner = NULL;
    fmi2Status st = g_fwd.DeSerializeFMUstate(me->c, b, size, &inner);
    if (st > fmi2Warning || !inner) return st > fmi2Warning ? st : fmi2Error;
    if (!(*s = wrap_state(inner, me->guid))) {
        g_fwd.FreeFMUstate(me->c, &inner);
        return refuse(me, "fmi2DeSerializeFMUstate: out of memory");
    }
    return st;
}
/* A state call on a registered instance (a handle this binary did not hand out: fmi2Error), wrapped in
 * before_call / after_call. */
#define STATE_CALL(expr)                                                \
    do {                                                                \
        Instance *me = registered_instance(c);                          \
        if (!me) return fmi2Error;                                      \
        fmi2Status pre_ = before_call(me);                              \
        if (pre_ > fmi2Warning) return pre_;                            \
        return after_call(me, (expr), pre_);                            \
    } while (0)

EXPORT fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) {
    if (!g_fwd.GetFMUstate || !s) return fmi2Error;
    STATE_CALL(get_fmu_state(me, s));
}
EXPORT fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) {
    if (!g_fwd.SetFMUstate) return fmi2Error;
    STATE_CALL(set_fmu_state(me, s));
}
EXPORT fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) {
    if (!g_fwd.FreeFMUstate) return fmi2Error;
    if (!s || !*s) return fmi2OK;
    STATE_CALL(free_fmu_state(me, s));
}
EXPORT fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *size) {
    if (!g_fwd.SerializedFMUstateSize) return fmi2Error;
    STATE_CALL(state_size(me, s, size));
}
EXPORT fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t size) {
    if (!g_fwd.SerializeFMUstate) return fmi2Error;
    STATE_CALL(serialize_state(me, s, b, size));
}
EXPORT fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate *s) {
    if (!g_fwd.DeSerializeFMUstate || !s) return fmi2Error;
    STATE_CALL(deserialize_state(me, b, size, s));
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
