/* A minimal native FMI 3.0 co-simulation host (the test suite's, issue 23): no Python anywhere in it.
 *
 *   fmi3_host PLAN
 *
 * The plan language of fmi2_host.c (values are %.17g text, so they round-trip exactly), for FMI 3.0:
 *   load NAME DIR MODELID     dlopen DIR/binaries/x86_64-linux/MODELID.so (RTLD_NOW|RTLD_LOCAL), check that all 75
 *                             FMI 3.0 functions are exported, print "version NAME <fmi3GetVersion>"
 *   inst INAME NAME TOKEN     fmi3InstantiateCoSimulation (resource path DIR/resources/); NULL prints "NULL INAME"
 *   enter|exit INAME          fmi3EnterInitializationMode(start 0) / fmi3ExitInitializationMode
 *   real|int INAME VR VALUE   fmi3SetFloat64 / fmi3SetInt32
 *   conn SRC VR DST VR        before DST steps: fmi3GetFloat64(SRC, VR) → fmi3SetFloat64(DST, VR)
 *   step INAME                append INAME to the stepping order
 *   out INAME VR              a column of the printed rows
 *   run N DT                  N communication steps of DT s at t = k*DT (k counts all steps); after each step print
 *                             "S k v1 v2 ..." (the out columns, %.17g)
 *   save|restore INAME        fmi3GetFMUState / fmi3SetFMUState (one slot per instance)
 *   serialize INAME           serialise the saved state, free it, deserialise it into the slot
 *   rewind K                  set the step counter k
 *   savefile INAME PATH       fmi3GetFMUState + fmi3SerializeFMUState, written to PATH (temporary name + rename),
 *                             state freed; prints "savefile INAME N bytes"
 *   loadfile INAME PATH       PATH read (at most 64 MiB), fmi3DeserializeFMUState + fmi3SetFMUState + free;
 *                             prints "loadfile INAME N bytes"
 *   tryload INAME PATH        as loadfile, but a refusal does not end the host: prints "tryload INAME status S"
 *   tryset INAME SRC          fmi3SetFMUState(INAME, the state saved in SRC's slot); prints "tryset INAME status S"
 *   get INAME VR              fmi3GetFloat64 of one value, printed "get INAME VR v" (%.17g)
 *   tryget INAME VR           the same, but a refusal does not end the host: "tryget INAME VR status S[ v]"
 *   tryreal INAME VR VALUE    fmi3SetFloat64 of one value; prints "tryreal INAME VR status S"
 *   reset INAME               fmi3Reset
 *   free INAME                fmi3Terminate + fmi3FreeInstance (drops its conns, outs and order entry)
 *   unload NAME               dlclose
 * Every FMI status other than fmi3OK ends the host with exit status 3; the FMU's log messages are printed as
 * "LOG instance status category: message".
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"

#define MAXN 64

typedef struct {
    char name[64];
    void *h;
    char dir[2048];
    fmi3GetVersionTYPE *GetVersion;
    fmi3InstantiateCoSimulationTYPE *InstantiateCoSimulation;
    fmi3FreeInstanceTYPE *FreeInstance;
    fmi3EnterInitializationModeTYPE *EnterInitializationMode;
    fmi3ExitInitializationModeTYPE *ExitInitializationMode;
    fmi3TerminateTYPE *Terminate;
    fmi3ResetTYPE *Reset;
    fmi3GetFloat64TYPE *GetFloat64;
    fmi3SetFloat64TYPE *SetFloat64;
    fmi3SetInt32TYPE *SetInt32;
    fmi3GetFMUStateTYPE *GetFMUState;
    fmi3SetFMUStateTYPE *SetFMUState;
    fmi3FreeFMUStateTYPE *FreeFMUState;
    fmi3SerializedFMUStateSizeTYPE *SerializedFMUStateSize;
    fmi3SerializeFMUStateTYPE *SerializeFMUState;
    fmi3DeserializeFMUStateTYPE *DeserializeFMUState;
    fmi3DoStepTYPE *DoStep;
} Fmu;

typedef struct {
    char name[64];
    Fmu *fmu;
    fmi3Instance c;
    fmi3FMUState state;
} Inst;

typedef struct {
    Inst *src, *dst;
    fmi3ValueReference svr, dvr;
} Conn;

typedef struct {
    Inst *inst;
    fmi3ValueReference vr;
} Out;

static Fmu fmus[MAXN];
static Inst insts[MAXN];
static Conn conns[MAXN * 4];
static Out outs[MAXN * 2];
static Inst *order[MAXN];
static int nconn, nout, norder;
static long step_k;

static const char *ALL[] = {
    "fmi3GetVersion", "fmi3SetDebugLogging", "fmi3InstantiateModelExchange", "fmi3InstantiateCoSimulation",
    "fmi3InstantiateScheduledExecution", "fmi3FreeInstance", "fmi3EnterInitializationMode",
    "fmi3ExitInitializationMode", "fmi3EnterEventMode", "fmi3Terminate", "fmi3Reset", "fmi3GetFloat32",
    "fmi3GetFloat64", "fmi3GetInt8", "fmi3GetUInt8", "fmi3GetInt16", "fmi3GetUInt16", "fmi3GetInt32",
    "fmi3GetUInt32", "fmi3GetInt64", "fmi3GetUInt64", "fmi3GetBoolean", "fmi3GetString", "fmi3GetBinary",
    "fmi3GetClock", "fmi3SetFloat32", "fmi3SetFloat64", "fmi3SetInt8", "fmi3SetUInt8", "fmi3SetInt16",
    "fmi3SetUInt16", "fmi3SetInt32", "fmi3SetUInt32", "fmi3SetInt64", "fmi3SetUInt64", "fmi3SetBoolean",
    "fmi3SetString", "fmi3SetBinary", "fmi3SetClock", "fmi3GetNumberOfVariableDependencies",
    "fmi3GetVariableDependencies", "fmi3GetFMUState", "fmi3SetFMUState", "fmi3FreeFMUState",
    "fmi3SerializedFMUStateSize", "fmi3SerializeFMUState", "fmi3DeserializeFMUState",
    "fmi3GetDirectionalDerivative", "fmi3GetAdjointDerivative", "fmi3EnterConfigurationMode",
    "fmi3ExitConfigurationMode", "fmi3GetIntervalDecimal", "fmi3GetIntervalFraction", "fmi3GetShiftDecimal",
    "fmi3GetShiftFraction", "fmi3SetIntervalDecimal", "fmi3SetIntervalFraction", "fmi3SetShiftDecimal",
    "fmi3SetShiftFraction", "fmi3EvaluateDiscreteStates", "fmi3UpdateDiscreteStates", "fmi3EnterContinuousTimeMode",
    "fmi3CompletedIntegratorStep", "fmi3SetTime", "fmi3SetContinuousStates", "fmi3GetContinuousStateDerivatives",
    "fmi3GetEventIndicators", "fmi3GetContinuousStates", "fmi3GetNominalsOfContinuousStates",
    "fmi3GetNumberOfEventIndicators", "fmi3GetNumberOfContinuousStates", "fmi3EnterStepMode",
    "fmi3GetOutputDerivatives", "fmi3DoStep", "fmi3ActivateModelPartition",
};

static void die(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    printf("ERROR ");
    vprintf(fmt, ap);
    printf("\n");
    va_end(ap);
    fflush(stdout);
    exit(3);
}

static void check(fmi3Status s, const char *what, const char *inst) {
    if (s != fmi3OK) die("%s(%s) returned status %d", what, inst, (int)s);
}

/* the instance environment is the host's Inst: FMI 3.0 passes no instance name to the callback */
static void log_message(fmi3InstanceEnvironment env, fmi3Status status, fmi3String cat, fmi3String msg) {
    const Inst *in = env;
    printf("LOG %s %d %s: %s\n", in ? in->name : "", (int)status, cat ? cat : "", msg ? msg : "");
    fflush(stdout);
}

static Fmu *find_fmu(const char *name) {
    for (int i = 0; i < MAXN; i++)
        if (fmus[i].h && strcmp(fmus[i].name, name) == 0) return &fmus[i];
    die("no loaded FMU %s", name);
    return NULL;
}

static Inst *find_inst(const char *name) {
    for (int i = 0; i < MAXN; i++)
        if (insts[i].c && strcmp(insts[i].name, name) == 0) return &insts[i];
    die("no instance %s", name);
    return NULL;
}

#define SYM(f, n) ((f)->n = (__typeof__((f)->n))dlsym((f)->h, "fmi3" #n))

static void cmd_load(const char *name, const char *dir, const char *id) {
    Fmu *f = NULL;
    for (int i = 0; i < MAXN && !f; i++)
        if (!fmus[i].h) f = &fmus[i];
    if (!f) die("too many FMUs");
    memset(f, 0, sizeof *f);
    char path[4096];
    snprintf(path, sizeof path, "%s/binaries/x86_64-linux/%s.so", dir, id);
    f->h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!f->h) die("dlopen %s: %s", path, dlerror());
    snprintf(f->name, sizeof f->name, "%s", name);
    snprintf(f->dir, sizeof f->dir, "%s", dir);
    for (size_t i = 0; i < sizeof ALL / sizeof *ALL; i++)
        if (!dlsym(f->h, ALL[i])) die("%s does not export %s", path, ALL[i]);
    SYM(f, GetVersion); SYM(f, InstantiateCoSimulation); SYM(f, FreeInstance); SYM(f, EnterInitializationMode);
    SYM(f, ExitInitializationMode); SYM(f, Terminate); SYM(f, Reset); SYM(f, GetFloat64); SYM(f, SetFloat64);
    SYM(f, SetInt32);
    SYM(f, GetFMUState); SYM(f, SetFMUState); SYM(f, FreeFMUState); SYM(f, SerializedFMUStateSize);
    SYM(f, SerializeFMUState); SYM(f, DeserializeFMUState); SYM(f, DoStep);
    printf("version %s %s\n", name, f->GetVersion());
}

static void cmd_inst(const char *iname, const char *fname, const char *token) {
    Fmu *f = find_fmu(fname);
    Inst *in = NULL;
    for (int i = 0; i < MAXN && !in; i++)
        if (!insts[i].c && !insts[i].name[0]) in = &insts[i];
    if (!in) die("too many instances");
    char resources[4200];
    snprintf(resources, sizeof resources, "%s/resources/", f->dir);
    snprintf(in->name, sizeof in->name, "%s", iname);
    in->fmu = f;
    in->state = NULL;
    in->c = f->InstantiateCoSimulation(in->name, token, resources, fmi3False, fmi3False, fmi3False, fmi3False, NULL,
                                       0, in, log_message, NULL);
    if (!in->c) {
        printf("NULL %s\n", iname);
        memset(in, 0, sizeof *in);
    }
}

static void cmd_free(const char *iname) {
    Inst *in = find_inst(iname);
    int k = 0;
    for (int i = 0; i < nconn; i++)
        if (conns[i].src != in && conns[i].dst != in) conns[k++] = conns[i];
    nconn = k;
    k = 0;
    for (int i = 0; i < nout; i++)
        if (outs[i].inst != in) outs[k++] = outs[i];
    nout = k;
    k = 0;
    for (int i = 0; i < norder; i++)
        if (order[i] != in) order[k++] = order[i];
    norder = k;
    if (in->state) check(in->fmu->FreeFMUState(in->c, &in->state), "fmi3FreeFMUState", iname);
    check(in->fmu->Terminate(in->c), "fmi3Terminate", iname);
    in->fmu->FreeInstance(in->c);
    memset(in, 0, sizeof *in);
}

static void cmd_run(long n, double dt) {
    for (long s = 0; s < n; s++) {
        double t = (double)step_k * dt;
        for (int i = 0; i < norder; i++) {
            Inst *in = order[i];
            for (int j = 0; j < nconn; j++) {
                if (conns[j].dst != in) continue;
                fmi3Float64 v;
                check(conns[j].src->fmu->GetFloat64(conns[j].src->c, &conns[j].svr, 1, &v, 1), "fmi3GetFloat64",
                      conns[j].src->name);
                check(in->fmu->SetFloat64(in->c, &conns[j].dvr, 1, &v, 1), "fmi3SetFloat64", in->name);
            }
            fmi3Boolean event = fmi3False, terminate = fmi3False, early = fmi3False;
            fmi3Float64 last = 0.0;
            check(in->fmu->DoStep(in->c, t, dt, fmi3True, &event, &terminate, &early, &last), "fmi3DoStep",
                  in->name);
            if (terminate || early) die("fmi3DoStep(%s): terminate %d, early return %d", in->name, terminate, early);
        }
        step_k++;
        printf("S %ld", step_k);
        for (int j = 0; j < nout; j++) {
            fmi3Float64 v;
            check(outs[j].inst->fmu->GetFloat64(outs[j].inst->c, &outs[j].vr, 1, &v, 1), "fmi3GetFloat64",
                  outs[j].inst->name);
            printf(" %.17g", v);
        }
        printf("\n");
    }
}

static void cmd_savefile(const char *iname, const char *path) {
    Inst *in = find_inst(iname);
    fmi3FMUState st = NULL;
    check(in->fmu->GetFMUState(in->c, &st), "fmi3GetFMUState", iname);
    size_t size = 0;
    check(in->fmu->SerializedFMUStateSize(in->c, st, &size), "fmi3SerializedFMUStateSize", iname);
    fmi3Byte *bytes = malloc(size ? size : 1);
    if (!bytes) die("out of memory");
    check(in->fmu->SerializeFMUState(in->c, st, bytes, size), "fmi3SerializeFMUState", iname);
    check(in->fmu->FreeFMUState(in->c, &st), "fmi3FreeFMUState", iname);
    char tmp[4200];
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    FILE *f = fopen(tmp, "wb");
    if (!f || fwrite(bytes, 1, size, f) != size || fclose(f) != 0) die("cannot write %s", tmp);
    if (rename(tmp, path) != 0) die("cannot rename %s to %s", tmp, path);
    free(bytes);
    printf("savefile %s %zu bytes\n", iname, size);
}

/* Returns the status of the first call that failed (fmi3OK when all succeeded); `strict` dies on a failure. */
static fmi3Status cmd_loadfile(const char *iname, const char *path, int strict) {
    Inst *in = find_inst(iname);
    FILE *f = fopen(path, "rb");
    if (!f) die("cannot open %s", path);
    size_t cap = 64u << 20, size = 0;
    fmi3Byte *bytes = malloc(cap);
    if (!bytes) die("out of memory");
    size = fread(bytes, 1, cap, f);
    if (!feof(f)) die("%s is larger than 64 MiB", path);
    fclose(f);
    fmi3FMUState st = NULL;
    fmi3Status s = in->fmu->DeserializeFMUState(in->c, bytes, size, &st);
    free(bytes);
    if (strict) check(s, "fmi3DeserializeFMUState", iname);
    if (s != fmi3OK) return s;
    s = in->fmu->SetFMUState(in->c, st);
    if (strict) check(s, "fmi3SetFMUState", iname);
    fmi3Status s2 = in->fmu->FreeFMUState(in->c, &st);
    if (strict) check(s2, "fmi3FreeFMUState", iname);
    if (strict) printf("loadfile %s %zu bytes\n", iname, size);
    return s != fmi3OK ? s : s2;
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s PLAN\n", argv[0]);
        return 2;
    }
    FILE *plan = fopen(argv[1], "r");
    if (!plan) {
        perror(argv[1]);
        return 2;
    }
    char line[8192];
    while (fgets(line, sizeof line, plan)) {
        char a[2048] = "", b[2048] = "", c[2048] = "", d[2048] = "", cmd[32] = "";
        int n = sscanf(line, "%31s %2047s %2047s %2047s %2047s", cmd, a, b, c, d);
        if (n <= 0 || cmd[0] == '#') continue;
        if (!strcmp(cmd, "load")) cmd_load(a, b, c);
        else if (!strcmp(cmd, "inst")) cmd_inst(a, b, c);
        else if (!strcmp(cmd, "enter")) {
            Inst *in = find_inst(a);
            check(in->fmu->EnterInitializationMode(in->c, fmi3False, 0.0, 0.0, fmi3False, 0.0),
                  "fmi3EnterInitializationMode", a);
        } else if (!strcmp(cmd, "exit")) {
            Inst *in = find_inst(a);
            check(in->fmu->ExitInitializationMode(in->c), "fmi3ExitInitializationMode", a);
        } else if (!strcmp(cmd, "real")) {
            Inst *in = find_inst(a);
            fmi3ValueReference vr = (fmi3ValueReference)strtoul(b, NULL, 10);
            fmi3Float64 v = strtod(c, NULL);
            check(in->fmu->SetFloat64(in->c, &vr, 1, &v, 1), "fmi3SetFloat64", a);
        } else if (!strcmp(cmd, "get") || !strcmp(cmd, "tryget")) {
            Inst *in = find_inst(a);
            fmi3ValueReference vr = (fmi3ValueReference)strtoul(b, NULL, 10);
            fmi3Float64 v = 0.0;
            fmi3Status s = in->fmu->GetFloat64(in->c, &vr, 1, &v, 1);
            if (cmd[0] == 'g') {
                check(s, "fmi3GetFloat64", a);
                printf("get %s %s %.17g\n", a, b, v);
            } else if (s == fmi3OK) {
                printf("tryget %s %s status %d %.17g\n", a, b, (int)s, v);
            } else {
                printf("tryget %s %s status %d\n", a, b, (int)s);
            }
        } else if (!strcmp(cmd, "tryreal")) {
            Inst *in = find_inst(a);
            fmi3ValueReference vr = (fmi3ValueReference)strtoul(b, NULL, 10);
            fmi3Float64 v = strtod(c, NULL);
            printf("tryreal %s %s status %d\n", a, b, (int)in->fmu->SetFloat64(in->c, &vr, 1, &v, 1));
        } else if (!strcmp(cmd, "reset")) {
            Inst *in = find_inst(a);
            check(in->fmu->Reset(in->c), "fmi3Reset", a);
        } else if (!strcmp(cmd, "int")) {
            Inst *in = find_inst(a);
            fmi3ValueReference vr = (fmi3ValueReference)strtoul(b, NULL, 10);
            fmi3Int32 v = (fmi3Int32)strtol(c, NULL, 10);
            check(in->fmu->SetInt32(in->c, &vr, 1, &v, 1), "fmi3SetInt32", a);
        } else if (!strcmp(cmd, "conn")) {
            conns[nconn++] = (Conn){find_inst(a), find_inst(c), (fmi3ValueReference)strtoul(b, NULL, 10),
                                    (fmi3ValueReference)strtoul(d, NULL, 10)};
        } else if (!strcmp(cmd, "step")) order[norder++] = find_inst(a);
        else if (!strcmp(cmd, "out")) outs[nout++] = (Out){find_inst(a), (fmi3ValueReference)strtoul(b, NULL, 10)};
        else if (!strcmp(cmd, "run")) cmd_run(strtol(a, NULL, 10), strtod(b, NULL));
        else if (!strcmp(cmd, "rewind")) step_k = strtol(a, NULL, 10);
        else if (!strcmp(cmd, "save")) {
            Inst *in = find_inst(a);
            if (in->state) check(in->fmu->FreeFMUState(in->c, &in->state), "fmi3FreeFMUState", a);
            check(in->fmu->GetFMUState(in->c, &in->state), "fmi3GetFMUState", a);
        } else if (!strcmp(cmd, "restore")) {
            Inst *in = find_inst(a);
            check(in->fmu->SetFMUState(in->c, in->state), "fmi3SetFMUState", a);
        } else if (!strcmp(cmd, "serialize")) {
            Inst *in = find_inst(a);
            size_t size = 0;
            check(in->fmu->SerializedFMUStateSize(in->c, in->state, &size), "fmi3SerializedFMUStateSize", a);
            fmi3Byte *bytes = malloc(size ? size : 1);
            check(in->fmu->SerializeFMUState(in->c, in->state, bytes, size), "fmi3SerializeFMUState", a);
            check(in->fmu->FreeFMUState(in->c, &in->state), "fmi3FreeFMUState", a);
            in->state = NULL;
            check(in->fmu->DeserializeFMUState(in->c, bytes, size, &in->state), "fmi3DeserializeFMUState", a);
            free(bytes);
            printf("serialized %s %zu bytes\n", a, size);
        } else if (!strcmp(cmd, "savefile")) cmd_savefile(a, b);
        else if (!strcmp(cmd, "loadfile")) cmd_loadfile(a, b, 1);
        else if (!strcmp(cmd, "tryload")) printf("tryload %s status %d\n", a, (int)cmd_loadfile(a, b, 0));
        else if (!strcmp(cmd, "tryset")) {
            Inst *in = find_inst(a), *src = find_inst(b);
            printf("tryset %s status %d\n", a, (int)in->fmu->SetFMUState(in->c, src->state));
        } else if (!strcmp(cmd, "free")) cmd_free(a);
        else if (!strcmp(cmd, "unload")) {
            Fmu *f = find_fmu(a);
            if (dlclose(f->h) != 0) die("dlclose %s: %s", a, dlerror());
            memset(f, 0, sizeof *f);
            printf("unloaded %s\n", a);
        } else die("unknown command %s", cmd);
        fflush(stdout);
    }
    fclose(plan);
    printf("done\n");
    return 0;
}
