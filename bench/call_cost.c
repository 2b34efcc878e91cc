/* The cost of one FMI 2.0 call through an FMU's native loader into pythonfmu (bench/loader_call_bench.py).
 *
 *   call_cost DIR MODELID GUID N IN_VR OUT_VR...
 *
 * Instantiates the FMU (file://DIR/resources), initialises it and prints, per call, the thread's CPU time in µs
 * (CLOCK_THREAD_CPUTIME_ID, fastest of 3 repeats of N calls):
 *   get1        fmi2GetReal of one value (the first OUT_VR)
 *   get_all     fmi2GetReal of all OUT_VRs in one call
 *   set1        fmi2SetReal of one value (IN_VR, its start value: the model does not move)
 *   step        fmi2DoStep of 1 ms
 *   step_get_1  fmi2DoStep, then each OUT_VR in its own fmi2GetReal (a host that reads one value per call)
 *   step_get_n  fmi2DoStep, then all OUT_VRs in one fmi2GetReal (a host that batches)
 * Any status other than fmi2OK: exit status 3. No Python in it: the loader starts the interpreter.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "fmi2Functions.h"

#define MAXV 64

static void logger(fmi2ComponentEnvironment e, fmi2String i, fmi2Status s, fmi2String c, fmi2String m, ...) {
    (void)e;
    (void)s;
    (void)c;
    fprintf(stderr, "LOG %s: %s\n", i ? i : "", m ? m : "");
}

static double now_us(void) {
    struct timespec t;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
    return t.tv_sec * 1e6 + t.tv_nsec * 1e-3;
}

static void ok(fmi2Status s, const char *what) {
    if (s != fmi2OK) {
        printf("ERROR %s returned status %d\n", what, (int)s);
        exit(3);
    }
}

#define SYM(name) fmi2##name##TYPE *name = (fmi2##name##TYPE *)dlsym(h, "fmi2" #name)
#define BEST(label, body)                                   \
    do {                                                    \
        double best = 1e300;                                \
        for (int rep = 0; rep < 3; rep++) {                 \
            double t0 = now_us();                           \
            for (long k = 0; k < n; k++) body;              \
            double dt = (now_us() - t0) / (double)n;        \
            if (dt < best) best = dt;                       \
        }                                                   \
        printf("%s %.4f\n", label, best);                   \
    } while (0)

int main(int argc, char **argv) {
    if (argc < 7) {
        fprintf(stderr, "usage: %s DIR MODELID GUID N IN_VR OUT_VR...\n", argv[0]);
        return 2;
    }
    const char *dir = argv[1], *id = argv[2], *guid = argv[3];
    long n = strtol(argv[4], NULL, 10);
    fmi2ValueReference in_vr = (fmi2ValueReference)strtoul(argv[5], NULL, 10), out[MAXV];
    size_t nout = 0;
    for (int i = 6; i < argc && nout < MAXV; i++) out[nout++] = (fmi2ValueReference)strtoul(argv[i], NULL, 10);
    char path[4096], uri[4200];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    snprintf(uri, sizeof uri, "file://%s/resources", dir);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!h) {
        printf("ERROR %s\n", dlerror());
        return 3;
    }
    SYM(Instantiate);
    SYM(SetupExperiment);
    SYM(EnterInitializationMode);
    SYM(ExitInitializationMode);
    SYM(GetReal);
    SYM(SetReal);
    SYM(DoStep);
    fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = Instantiate("bench", fmi2CoSimulation, guid, uri, &cb, fmi2False, fmi2False);
    if (!c) {
        printf("ERROR fmi2Instantiate returned NULL\n");
        return 3;
    }
    ok(SetupExperiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment");
    ok(EnterInitializationMode(c), "fmi2EnterInitializationMode");
    ok(ExitInitializationMode(c), "fmi2ExitInitializationMode");
    double v[MAXV], x;
    ok(GetReal(c, &in_vr, 1, &x), "fmi2GetReal");
    double t = 0.0;
    BEST("get1", ok(GetReal(c, out, 1, v), "fmi2GetReal"));
    BEST("get_all", ok(GetReal(c, out, nout, v), "fmi2GetReal"));
    BEST("set1", ok(SetReal(c, &in_vr, 1, &x), "fmi2SetReal"));
    BEST("step", (ok(DoStep(c, t, 1e-3, fmi2True), "fmi2DoStep"), t += 1e-3));
    BEST("step_get_1", {
        ok(DoStep(c, t, 1e-3, fmi2True), "fmi2DoStep");
        t += 1e-3;
        for (size_t i = 0; i < nout; i++) ok(GetReal(c, &out[i], 1, &v[i]), "fmi2GetReal");
    });
    BEST("step_get_n", {
        ok(DoStep(c, t, 1e-3, fmi2True), "fmi2DoStep");
        t += 1e-3;
        ok(GetReal(c, out, nout, v), "fmi2GetReal");
    });
    printf("done\n");
    return 0;
}
