/* The Windows half of the native loader (included by fmu_loader.c when _WIN32; cross-compiled with MinGW-w64 into
 * each FMU's binaries/win64/<modelIdentifier>.dll). The same job as on POSIX, with Windows means:
 *
 * - pythonfmu's DLL (kept beside this one as <modelIdentifier>.pythonfmu.dll) imports the Python C API from
 *   python3.dll (the stable ABI) by name. Before loading it, this loader loads the chosen interpreter's
 *   python3<minor>.dll (say python311.dll) and the python3.dll beside it by full path, so the by-name import
 *   resolves to that interpreter (a module already loaded is used for a later load of the same name).
 * - Which Python: $HLTST_FMU_PYTHON if set (only that one); else the interpreter that built the FMU
 *   (resources/hltst_python.txt; useful when it was built on Windows); else python3.exe, python.exe and the
 *   py launcher (`py -3.<minor>`) found on PATH, in that order. Each candidate is probed in a child process
 *   (`-X utf8 -c ...`, no window, 60 s at most): version 3.<minor>, pythonXY.dll with python3.dll beside it,
 *   numpy importable. When the host already runs an interpreter (python3.dll or python3<minor>.dll loaded and
 *   initialised, e.g. fmpy), that one is used.
 * - Starting it: Py_SetPythonHome(its sys.base_prefix), Py_SetProgramName(its sys.executable), Py_InitializeEx(0)
 *   (no signal handlers), then sys.executable and sys.path set to the probed interpreter's (so a virtual
 *   environment's site-packages are seen), and the GIL released.
 * - Several FMUs starting Python at once are serialised with a named mutex of this process.
 *
 * The FMI 3.0 variant (fmu_loader3.c) includes this file the same way (pythonfmu3's DLL imports python3.dll too).
 *
 * Verified here (Linux, cross toolchain): that it compiles and exports every FMI 2.0 co-simulation function (every
 * FMI 3.0 function for the FMI 3.0 variant).
 * Not verified here: running it on Windows.
 */

#define HOST_LOCK_T HANDLE
#define HOST_LOCK_NONE NULL
#define FIX_HINT "HLTST_FMU_PYTHON=C:\\path\\to\\python.exe"
#define LIB_NAME "python3.dll"
#define PROBE_OUT_MAX 32768

typedef struct {
    int major, minor;
    char abiflags[16];
    char libpython[PATH_MAX]; /* pythonXY.dll, with python3.dll in the same folder */
    char executable[PATH_MAX];
    char home[PATH_MAX];
    char setup[PROBE_OUT_MAX]; /* a Python literal: (sys.executable, sys.path without the -c entry) */
    char numpy[256];
} Probe;

static int to_wide(const char *s, wchar_t *w, int cap) {
    return MultiByteToWideChar(CP_UTF8, 0, s, -1, w, cap) > 0 ? 0 : -1;
}

static void to_utf8(const wchar_t *w, char *s, int cap) {
    if (WideCharToMultiByte(CP_UTF8, 0, w, -1, s, cap, NULL, NULL) <= 0) s[0] = '\0';
}

static void last_error(char *why, size_t cap, const char *what) {
    DWORD e = GetLastError();
    char text[512] = "";
    FormatMessageA(FORMAT_MESSAGE_FROM_SYSTEM | FORMAT_MESSAGE_IGNORE_INSERTS, NULL, e, 0, text, sizeof text, NULL);
    text[strcspn(text, "\r\n")] = '\0';
    snprintf(why, cap, "%s: error %lu%s%s", what, (unsigned long)e, text[0] ? ": " : "", text);
}

static int is_file(const char *path) {
    wchar_t w[PATH_MAX];
    if (to_wide(path, w, PATH_MAX) != 0) return 0;
    DWORD a = GetFileAttributesW(w);
    return a != INVALID_FILE_ATTRIBUTES && !(a & FILE_ATTRIBUTE_DIRECTORY);
}

static HMODULE load_dll(const char *path) {
    wchar_t w[PATH_MAX];
    if (to_wide(path, w, PATH_MAX) != 0) return NULL;
    /* its own folder first for its dependencies (vcruntime140.dll beside python311.dll) */
    return LoadLibraryExW(w, NULL, LOAD_WITH_ALTERED_SEARCH_PATH);
}

/* Folder of this DLL and its file stem (the model identifier). */
static int self_location(char *dir, size_t dcap, char *stem, size_t scap) {
    HMODULE m = NULL;
    if (!GetModuleHandleExW(GET_MODULE_HANDLE_EX_FLAG_FROM_ADDRESS | GET_MODULE_HANDLE_EX_FLAG_UNCHANGED_REFCOUNT,
                            (LPCWSTR)(void *)&self_location, &m))
        return -1;
    wchar_t w[PATH_MAX];
    DWORD n = GetModuleFileNameW(m, w, PATH_MAX);
    if (n == 0 || n >= PATH_MAX) return -1;
    char path[PATH_MAX];
    to_utf8(w, path, sizeof path);
    char *slash = strrchr(path, '\\');
    char *fwd = strrchr(path, '/');
    if (fwd && (!slash || fwd > slash)) slash = fwd;
    snprintf(stem, scap, "%s", slash ? slash + 1 : path);
    char *dot = strrchr(stem, '.');
    if (dot && _stricmp(dot, ".dll") == 0) *dot = '\0';
    if (slash) {
        *slash = '\0';
        snprintf(dir, dcap, "%s", path);
    } else {
        snprintf(dir, dcap, ".");
    }
    return 0;
}

/* `name` in a folder of PATH (';'-separated), or -1. */
static int which(const char *name, char *out, size_t cap) {
    const wchar_t *wp = _wgetenv(L"PATH");
    if (!wp || !*wp) return -1;
    size_t wn = wcslen(wp);
    char *path = malloc(wn * 3 + 1);
    if (!path) return -1;
    to_utf8(wp, path, (int)(wn * 3 + 1));
    int found = -1;
    for (char *p = path; *p && found != 0;) {
        size_t n = strcspn(p, ";");
        char dirbuf[PATH_MAX];
        if (n > 0 && n < sizeof dirbuf - 64) {
            snprintf(dirbuf, sizeof dirbuf, "%.*s", (int)n, p);
            size_t k = strlen(dirbuf);
            if (dirbuf[0] == '"' && k > 1 && dirbuf[k - 1] == '"') { /* a quoted PATH entry */
                memmove(dirbuf, dirbuf + 1, k - 2);
                dirbuf[k - 2] = '\0';
            }
            snprintf(out, cap, "%s\\%s", dirbuf, name);
            if (is_file(out)) found = 0;
        }
        p += n;
        if (*p == ';') p++;
    }
    free(path);
    return found;
}

/* PATH's candidates after $HLTST_FMU_PYTHON and the recorded interpreter: python3.exe, python.exe, py -3.<minor>. */
static int path_candidates(Cand *cand, int n) {
    if (which("python3.exe", cand[n].path, sizeof cand[n].path) == 0) cand[n++].label = "python3 on PATH";
    if (which("python.exe", cand[n].path, sizeof cand[n].path) == 0) cand[n++].label = "python on PATH";
    if (which("py.exe", cand[n].path, sizeof cand[n].path) == 0) {
        snprintf(cand[n].arg, sizeof cand[n].arg, "-%d.%d", PY_MAJOR_VERSION, PY_MINOR_VERSION);
        cand[n++].label = "the py launcher on PATH";
    }
    return n;
}

/* No double quote and no backslash in it: it is one quoted argument of a Windows command line. */
static const char PROBE[] =
    "import os, sys\n"
    "v = sys.version_info\n"
    "print('version %d %d' % (v[0], v[1]))\n"
    "print('abiflags ' + (getattr(sys, 'abiflags', '') or '-'))\n"
    "lib = ''\n"
    "for d in (os.path.dirname(getattr(sys, '_base_executable', '') or sys.executable), sys.base_prefix):\n"
    "    n = os.path.join(d, 'python%d%d.dll' % (v[0], v[1]))\n"
    "    if os.path.isfile(n) and os.path.isfile(os.path.join(d, 'python3.dll')):\n"
    "        lib = n\n"
    "        break\n"
    "print('libpython ' + (lib or '-'))\n"
    "print('executable ' + sys.executable)\n"
    "print('home ' + sys.base_prefix)\n"
    "print('setup ' + repr((sys.executable, sys.path[1:])))\n"
    "try:\n"
    "    import numpy\n"
    "    print('numpy ok')\n"
    "except Exception as e:\n"
    "    print('numpy ' + ((str(e).splitlines() or [type(e).__name__])[0] or 'import failed'))\n";

static char g_probe_out[PROBE_OUT_MAX + PATH_MAX * 4];

/* Run the candidate with -c PROBE (no shell, no window), read its output within 60 s. 0 and *p filled, or -1. */
static int probe_python(const Cand *cand, Probe *p, char *why, size_t wcap) {
    if (!is_file(cand->path)) {
        snprintf(why, wcap, "no such file");
        return -1;
    }
    size_t clen = strlen(cand->path) + strlen(cand->arg) + sizeof PROBE + 64;
    char *cmd = malloc(clen);
    wchar_t *wcmd = malloc(clen * sizeof(wchar_t));
    wchar_t wexe[PATH_MAX];
    if (!cmd || !wcmd || to_wide(cand->path, wexe, PATH_MAX) != 0) {
        free(cmd);
        free(wcmd);
        snprintf(why, wcap, "out of memory");
        return -1;
    }
    snprintf(cmd, clen, "\"%s\"%s%s -X utf8 -c \"%s\"", cand->path, cand->arg[0] ? " " : "", cand->arg, PROBE);
    to_wide(cmd, wcmd, (int)clen);
    free(cmd);
    SECURITY_ATTRIBUTES sa = {sizeof sa, NULL, TRUE};
    HANDLE rd = NULL, wr = NULL;
    if (!CreatePipe(&rd, &wr, &sa, 0)) {
        free(wcmd);
        last_error(why, wcap, "CreatePipe");
        return -1;
    }
    SetHandleInformation(rd, HANDLE_FLAG_INHERIT, 0);
    HANDLE nul = CreateFileW(L"NUL", GENERIC_READ | GENERIC_WRITE, FILE_SHARE_READ | FILE_SHARE_WRITE, &sa,
                             OPEN_EXISTING, 0, NULL);
    STARTUPINFOW si;
    memset(&si, 0, sizeof si);
    si.cb = sizeof si;
    si.dwFlags = STARTF_USESTDHANDLES;
    si.hStdInput = nul;
    si.hStdOutput = wr;
    si.hStdError = nul;
    PROCESS_INFORMATION pi;
    BOOL started = CreateProcessW(wexe, wcmd, NULL, NULL, TRUE, CREATE_NO_WINDOW, NULL, NULL, &si, &pi);
    free(wcmd);
    CloseHandle(wr);
    if (nul != INVALID_HANDLE_VALUE) CloseHandle(nul);
    if (!started) {
        CloseHandle(rd);
        last_error(why, wcap, "cannot run it");
        return -1;
    }
    char *out = g_probe_out;
    size_t len = 0, cap = sizeof g_probe_out;
    ULONGLONG t0 = GetTickCount64();
    int timed_out = 0;
    for (;;) {
        DWORD avail = 0, got = 0;
        if (!PeekNamedPipe(rd, NULL, 0, NULL, &avail, NULL)) break; /* the child closed its end: all read */
        if (avail > 0) {
            DWORD want = (DWORD)(cap - 1 - len) < avail ? (DWORD)(cap - 1 - len) : avail;
            if (!ReadFile(rd, out + len, want, &got, NULL) || got == 0) break;
            len += got;
            if (len >= cap - 1) break;
            continue;
        }
        if (GetTickCount64() - t0 > 60000) {
            timed_out = 1;
            break;
        }
        Sleep(5);
    }
    out[len] = '\0';
    CloseHandle(rd);
    if (timed_out) TerminateProcess(pi.hProcess, 1);
    WaitForSingleObject(pi.hProcess, 10000);
    DWORD status = 0;
    GetExitCodeProcess(pi.hProcess, &status);
    CloseHandle(pi.hProcess);
    CloseHandle(pi.hThread);
    if (timed_out) {
        snprintf(why, wcap, "did not answer within 60 s");
        return -1;
    }
    memset(p, 0, sizeof *p);
    p->major = -1;
    char *save = NULL;
    for (char *line = strtok_r(out, "\r\n", &save); line; line = strtok_r(NULL, "\r\n", &save)) {
        if (strncmp(line, "version ", 8) == 0) sscanf(line + 8, "%d %d", &p->major, &p->minor);
        else if (strncmp(line, "abiflags ", 9) == 0) snprintf(p->abiflags, sizeof p->abiflags, "%s", line + 9);
        else if (strncmp(line, "libpython ", 10) == 0) snprintf(p->libpython, sizeof p->libpython, "%s", line + 10);
        else if (strncmp(line, "executable ", 11) == 0) snprintf(p->executable, sizeof p->executable, "%s", line + 11);
        else if (strncmp(line, "home ", 5) == 0) snprintf(p->home, sizeof p->home, "%s", line + 5);
        else if (strncmp(line, "setup ", 6) == 0) snprintf(p->setup, sizeof p->setup, "%s", line + 6);
        else if (strncmp(line, "numpy ", 6) == 0) snprintf(p->numpy, sizeof p->numpy, "%s", line + 6);
    }
    if (p->major < 0 || !p->libpython[0] || !p->numpy[0] || !p->setup[0]) {
        snprintf(why, wcap, "does not run as a CPython 3 interpreter (exit status %lu)", (unsigned long)status);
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
        snprintf(why, wcap, "has no python%d%d.dll with python3.dll beside it", p->major, p->minor);
        return -1;
    }
    if (strcmp(p->numpy, "ok") != 0) {
        snprintf(why, wcap, "has no usable numpy: %s", p->numpy);
        return -1;
    }
    return 0;
}

typedef int (*py_int_void)(void);
typedef void (*py_void_int)(int);
typedef void *(*py_ptr_void)(void);
typedef void (*py_void_wstr)(const wchar_t *);
typedef int (*py_int_str)(const char *);

/* python3.dll from the folder of `libpython` (pythonfmu's DLL imports the C API from it by that name). */
static int load_python3_beside(const char *libpython, char *why, size_t wcap) {
    char path[PATH_MAX];
    snprintf(path, sizeof path, "%s", libpython);
    char *slash = strrchr(path, '\\');
    char *fwd = strrchr(path, '/');
    if (fwd && (!slash || fwd > slash)) slash = fwd;
    snprintf(slash ? slash + 1 : path, sizeof path - (size_t)(slash ? slash + 1 - path : 0), "python3.dll");
    if (!load_dll(path)) {
        last_error(why, wcap, path);
        return -1;
    }
    return 0;
}

static wchar_t g_home[PATH_MAX], g_program[PATH_MAX]; /* Python keeps these pointers */

/* 0 when the interpreter runs; -1 when its DLL could not be loaded; -2 when it is loaded but did not start. */
static int start_python(const Cand *cand, const Probe *p, char *why, size_t wcap) {
    (void)cand;
    HMODULE lib = load_dll(p->libpython);
    if (!lib) {
        last_error(why, wcap, p->libpython);
        return -1;
    }
    if (load_python3_beside(p->libpython, why, wcap) != 0) return -2;
    py_int_void is_init = (py_int_void)(void *)GetProcAddress(lib, "Py_IsInitialized");
    py_void_int initialize = (py_void_int)(void *)GetProcAddress(lib, "Py_InitializeEx");
    py_ptr_void save_thread = (py_ptr_void)(void *)GetProcAddress(lib, "PyEval_SaveThread");
    py_int_str run = (py_int_str)(void *)GetProcAddress(lib, "PyRun_SimpleString");
    py_void_wstr set_home = (py_void_wstr)(void *)GetProcAddress(lib, "Py_SetPythonHome");
    py_void_wstr set_program = (py_void_wstr)(void *)GetProcAddress(lib, "Py_SetProgramName");
    if (!is_init || !initialize || !save_thread || !run) {
        snprintf(why, wcap, "%s lacks the Python initialisation API", p->libpython);
        return -2;
    }
    if (is_init()) return 0;
    if (set_home && to_wide(p->home, g_home, PATH_MAX) == 0) set_home(g_home);
    if (set_program && to_wide(p->executable, g_program, PATH_MAX) == 0) set_program(g_program);
    initialize(0); /* 0: the host owns the signals */
    static char code[PROBE_OUT_MAX + 64];
    snprintf(code, sizeof code, "import sys\nsys.executable, sys.path[:] = %s\n", p->setup);
    if (run(code) != 0) {
        snprintf(why, wcap, "setting sys.executable and sys.path of %s failed", p->executable);
        save_thread();
        return -2;
    }
    save_thread(); /* release the GIL: pythonfmu takes it with PyGILState_Ensure on every call */
    return 0;
}

static void unload_pythonfmu(void) {
    lock(&g_lock);
    HMODULE h = (HMODULE)g_pythonfmu;
    g_pythonfmu = NULL;
    memset(&g_fwd, 0, sizeof g_fwd);
    unlock(&g_lock);
    if (!h) return;
    void (*finalize)(void) = (void (*)(void))(void *)GetProcAddress(h, "finalizePythonInterpreter");
    if (finalize) finalize(); /* release pythonfmu's interpreter handle now, once (see the top of fmu_loader.c) */
    FreeLibrary(h);
}

static int load_pythonfmu(const char *dir, const char *stem, char *why, size_t wcap) {
    char path[PATH_MAX];
    snprintf(path, sizeof path, "%s\\%s.pythonfmu.dll", dir, stem);
    HMODULE h = load_dll(path);
    if (!h) {
        last_error(why, wcap, path);
        return -1;
    }
    void **slots = (void **)&g_fwd;
    for (size_t i = 0; i < sizeof FORWARD_NAMES / sizeof *FORWARD_NAMES; i++) {
        slots[i] = (void *)GetProcAddress(h, FORWARD_NAMES[i]);
        if (!slots[i]) {
            snprintf(why, wcap, "%s does not export %s", path, FORWARD_NAMES[i]);
            memset(&g_fwd, 0, sizeof g_fwd);
            FreeLibrary(h);
            return -1;
        }
    }
    g_pythonfmu = (void *)h;
    if (!g_atexit_registered) {
        atexit(unload_pythonfmu);
        g_atexit_registered = 1;
    }
    return 0;
}

/* An interpreter the host already runs (python3.dll or python3<minor>.dll loaded and initialised); python3.dll is
 * then loaded from beside it when it is not yet. */
static int python_running(void) {
    char name[32];
    snprintf(name, sizeof name, "python%d%d.dll", PY_MAJOR_VERSION, PY_MINOR_VERSION);
    HMODULE m = GetModuleHandleA("python3.dll");
    HMODULE full = GetModuleHandleA(name);
    HMODULE probe = m ? m : full;
    if (!probe) return 0;
    py_int_void is_init = (py_int_void)(void *)GetProcAddress(probe, "Py_IsInitialized");
    if (!is_init || !is_init()) return 0;
    if (!m && full) {
        wchar_t w[PATH_MAX];
        char path[PATH_MAX], why[512];
        DWORD n = GetModuleFileNameW(full, w, PATH_MAX);
        if (n == 0 || n >= PATH_MAX) return 0;
        to_utf8(w, path, sizeof path);
        if (load_python3_beside(path, why, sizeof why) != 0) return 0;
    }
    return 1;
}

static HANDLE host_lock(void) {
    wchar_t name[64];
    swprintf(name, 64, L"Local\\hltst-fmu-python-%lu", (unsigned long)GetCurrentProcessId());
    HANDLE m = CreateMutexW(NULL, FALSE, name);
    if (m) WaitForSingleObject(m, INFINITE);
    return m;
}

static void host_unlock(HANDLE m) {
    if (!m) return;
    ReleaseMutex(m);
    CloseHandle(m);
}
