/* A minimal native FMI 2.0 co-simulation host (the test suite's, issue 12): no Python anywhere in it.
 *
 *   fmi2_host PLAN
 *
 * PLAN is a text file, one command per line (values are %.17g text, so they round-trip exactly):
 *   load NAME DIR MODELID     dlopen DIR/binaries/linux64/MODELID.so (RTLD_NOW|RTLD_LOCAL), resolve all 34 FMI 2.0
 *                             co-simulation functions, print "platform NAME <typesPlatform> <version>"
 *   inst INAME NAME GUID      fmi2Instantiate (resources file://DIR/resources); a NULL instance prints "NULL INAME"
 *   setup|enter|exit INAME    fmi2SetupExperiment(start 0) / fmi2EnterInitializationMode / fmi2ExitInitializationMode
 *   real|int INAME VR VALUE   fmi2SetReal / fmi2SetInteger
 *   conn SRC VR DST VR        before DST steps: fmi2GetReal(SRC, VR) → fmi2SetReal(DST, VR)
 *   step INAME                append INAME to the stepping order
 *   out INAME VR              a column of the printed rows
 *   run N DT                  N communication steps of DT s at t = k*DT (k counts all steps); after each step print
 *                             "S k v1 v2 ..." (the out columns, %.17g)
 *   save|restore INAME        fmi2GetFMUstate / fmi2SetFMUstate (one slot per instance)
 *   serialize INAME           serialize the saved state, free it, deserialize it into the slot
 *   rewind K                  set the step counter k
 *   savefile INAME PATH       fmi2GetFMUstate + fmi2SerializeFMUstate, written to PATH (temporary name + rename),
 *                             state freed; prints "savefile INAME N bytes"
 *   loadfile INAME PATH       PATH read (at most 64 MiB), fmi2DeSerializeFMUstate + fmi2SetFMUstate + free (as
 *                             fmusim's --initial-fmu-state-file); prints "loadfile INAME N bytes"
 *   tryload INAME PATH        as loadfile, but a refusal does not end the host: prints "tryload INAME status S"
 *   tryset INAME SRC          fmi2SetFMUstate(INAME, the state saved in SRC's slot); prints "tryset INAME status S"
 *   get INAME VR              fmi2GetReal of one value, printed "get INAME VR v" (%.17g)
 *   tryget INAME VR           the same, but a refusal does not end the host: "tryget INAME VR status S[ v]"
 *   tryreal INAME VR VALUE    fmi2SetReal of one value; prints "tryreal INAME VR status S"
 *   reset INAME               fmi2Reset
 *   free INAME                fmi2Terminate + fmi2FreeInstance (drops its conns, outs and order entry)
 *   unload NAME               dlclose
 * Every FMI status other than fmi2OK ends the host with exit status 3; the FMU's log messages are printed as
 * "LOG instance status category: message".
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

#define MAXN 64

typedef struct {
    char name[64];
    void *h;
    char dir[2048];
    fmi2GetTypesPlatformTYPE *GetTypesPlatform;
    fmi2GetVersionTYPE *GetVersion;
    fmi2InstantiateTYPE *Instantiate;
    fmi2FreeInstanceTYPE *FreeInstance;
    fmi2SetupExperimentTYPE *SetupExperiment;
    fmi2EnterInitializationModeTYPE *EnterInitializationMode;
    fmi2ExitInitializationModeTYPE *ExitInitializationMode;
    fmi2TerminateTYPE *Terminate;
    fmi2ResetTYPE *Reset;
    fmi2GetRealTYPE *GetReal;
    fmi2SetRealTYPE *SetReal;
    fmi2SetIntegerTYPE *SetInteger;
    fmi2GetFMUstateTYPE *GetFMUstate;
    fmi2SetFMUstateTYPE *SetFMUstate;
    fmi2FreeFMUstateTYPE *FreeFMUstate;
    fmi2SerializedFMUstateSizeTYPE *SerializedFMUstateSize;
    fmi2SerializeFMUstateTYPE *SerializeFMUstate;
    fmi2DeSerializeFMUstateTYPE *DeSerializeFMUstate;
    fmi2DoStepTYPE *DoStep;
} Fmu;

typedef struct {
    char name[64];
    Fmu *fmu;
    fmi2Component c;
    fmi2FMUstate state;
} Inst;

typedef struct {
    Inst *src, *dst;
    fmi2ValueReference svr, dvr;
} Conn;

typedef struct {
    Inst *inst;
    fmi2ValueReference vr;
} Out;

static Fmu fmus[MAXN];
static Inst insts[MAXN];
static Conn conns[MAXN * 4];
static Out outs[MAXN * 2];
static Inst *order[MAXN];
static int nconn, nout, norder;
static long step_k;

static const char *ALL[] = {
    "fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2SetDebugLogging", "fmi2Instantiate", "fmi2FreeInstance",
    "fmi2SetupExperiment", "fmi2EnterInitializationMode", "fmi2ExitInitializationMode", "fmi2Terminate",
    "fmi2Reset", "fmi2GetReal", "fmi2GetInteger", "fmi2GetBoolean", "fmi2GetString", "fmi2SetReal",
    "fmi2SetInteger", "fmi2SetBoolean", "fmi2SetString", "fmi2GetFMUstate", "fmi2SetFMUstate", "fmi2FreeFMUstate",
    "fmi2SerializedFMUstateSize", "fmi2SerializeFMUstate", "fmi2DeSerializeFMUstate",
    "fmi2GetDirectionalDerivative", "fmi2SetRealInputDerivatives", "fmi2GetRealOutputDerivatives", "fmi2DoStep",
    "fmi2CancelStep", "fmi2GetStatus", "fmi2GetRealStatus", "fmi2GetIntegerStatus", "fmi2GetBooleanStatus",
    "fmi2GetStringStatus",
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

static void check(fmi2Status s, const char *what, const char *inst) {
    if (s != fmi2OK) die("%s(%s) returned status %d", what, inst, (int)s);
}

static void logger(fmi2ComponentEnvironment env, fmi2String inst, fmi2Status status, fmi2String cat,
                   fmi2String msg, ...) {
    (void)env;
    char buf[8192];
    va_list ap;
    va_start(ap, msg);
    vsnprintf(buf, sizeof buf, msg, ap);
    va_end(ap);
    printf("LOG %s %d %s: %s\n", inst ? inst : "", (int)status, cat ? cat : "", buf);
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

#define SYM(f, n) ((f)->n = (__typeof__((f)->n))dlsym((f)->h, "fmi2" #n))

static void cmd_load(const char *name, const char *dir, const char *id) {
    Fmu *f = NULL;
    for (int i = 0; i < MAXN && !f; i++)
        if (!fmus[i].h) f = &fmus[i];
    if (!f) die("too many FMUs");
    memset(f, 0, sizeof *f);
    char path[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, id);
    f->h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (!f->h) die("dlopen %s: %s", path, dlerror());
    snprintf(f->name, sizeof f->name, "%s", name);
    snprintf(f->dir, sizeof f->dir, "%s", dir);
    for (size_t i = 0; i < sizeof ALL / sizeof *ALL; i++)
        if (!dlsym(f->h, ALL[i])) die("%s does not export %s", path, ALL[i]);
    SYM(f, GetTypesPlatform); SYM(f, GetVersion); SYM(f, Instantiate); SYM(f, FreeInstance);
    SYM(f, SetupExperiment); SYM(f, EnterInitializationMode); SYM(f, ExitInitializationMode); SYM(f, Terminate);
    SYM(f, Reset);
    SYM(f, GetReal); SYM(f, SetReal); SYM(f, SetInteger); SYM(f, GetFMUstate); SYM(f, SetFMUstate);
    SYM(f, FreeFMUstate); SYM(f, SerializedFMUstateSize); SYM(f, SerializeFMUstate); SYM(f, DeSerializeFMUstate);
    SYM(f, DoStep);
    printf("platform %s %s %s\n", name, f->GetTypesPlatform(), f->GetVersion());
}

static fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};

static void cmd_inst(const char *iname, const char *fname, const char *guid) {
    Fmu *f = find_fmu(fname);
    Inst *in = NULL;
    for (int i = 0; i < MAXN && !in; i++)
        if (!insts[i].c) in = &insts[i];
    if (!in) die("too many instances");
    char uri[4200];
    snprintf(uri, sizeof uri, "file://%s/resources", f->dir);
    snprintf(in->name, sizeof in->name, "%s", iname);
    in->fmu = f;
    in->state = NULL;
    in->c = f->Instantiate(in->name, fmi2CoSimulation, guid, uri, &callbacks, fmi2False, fmi2False);
    if (!in->c) printf("NULL %s\n", iname);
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
    if (in->state) check(in->fmu->FreeFMUstate(in->c, &in->state), "fmi2FreeFMUstate", iname);
    check(in->fmu->Terminate(in->c), "fmi2Terminate", iname);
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
                fmi2Real v;
                check(conns[j].src->fmu->GetReal(conns[j].src->c, &conns[j].svr, 1, &v), "fmi2GetReal",
                      conns[j].src->name);
                check(in->fmu->SetReal(in->c, &conns[j].dvr, 1, &v), "fmi2SetReal", in->name);
            }
            check(in->fmu->DoStep(in->c, t, dt, fmi2True), "fmi2DoStep", in->name);
        }
        step_k++;
        printf("S %ld", step_k);
        for (int j = 0; j < nout; j++) {
            fmi2Real v;
            check(outs[j].inst->fmu->GetReal(outs[j].inst->c, &outs[j].vr, 1, &v), "fmi2GetReal", outs[j].inst->name);
            printf(" %.17g", v);
        }
        printf("\n");
    }
}

static void cmd_savefile(const char *iname, const char *path) {
    Inst *in = find_inst(iname);
    fmi2FMUstate st = NULL;
    check(in->fmu->GetFMUstate(in->c, &st), "fmi2GetFMUstate", iname);
    size_t size = 0;
    check(in->fmu->SerializedFMUstateSize(in->c, st, &size), "fmi2SerializedFMUstateSize", iname);
    fmi2Byte *bytes = malloc(size ? size : 1);
    if (!bytes) die("out of memory");
    check(in->fmu->SerializeFMUstate(in->c, st, bytes, size), "fmi2SerializeFMUstate", iname);
    check(in->fmu->FreeFMUstate(in->c, &st), "fmi2FreeFMUstate", iname);
    char tmp[4200];
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    FILE *f = fopen(tmp, "wb");
    if (!f || fwrite(bytes, 1, size, f) != size || fclose(f) != 0) die("cannot write %s", tmp);
    if (rename(tmp, path) != 0) die("cannot rename %s to %s", tmp, path);
    free(bytes);
    printf("savefile %s %zu bytes\n", iname, size);
}

/* Returns the status of the first call that failed (fmi2OK when all succeeded); `strict` dies on a failure. */
static fmi2Status cmd_loadfile(const char *iname, const char *path, int strict) {
    Inst *in = find_inst(iname);
    FILE *f = fopen(path, "rb");
    if (!f) die("cannot open %s", path);
    size_t cap = 64u << 20, size = 0;
    fmi2Byte *bytes = malloc(cap);
    if (!bytes) die("out of memory");
    size = fread(bytes, 1, cap, f);
    if (!feof(f)) die("%s is larger than 64 MiB", path);
    fclose(f);
    fmi2FMUstate st = NULL;
    fmi2Status s = in->fmu->DeSerializeFMUstate(in->c, bytes, size, &st);
    free(bytes);
    if (strict) check(s, "fmi2DeSerializeFMUstate", iname);
    if (s != fmi2OK) return s;
    s = in->fmu->SetFMUstate(in->c, st);
    if (strict) check(s, "fmi2SetFMUstate", iname);
    fmi2Status s2 = in->fmu->FreeFMUstate(in->c, &st);
    if (strict) check(s2, "fmi2FreeFMUstate", iname);
    if (strict) printf("loadfile %s %zu bytes\n", iname, size);
    return s != fmi2OK ? s : s2;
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
        else if (!strcmp(cmd, "setup")) {
            Inst *in = find_inst(a);
            check(in->fmu->SetupExperiment(in->c, fmi2False, 0.0, 0.0, fmi2False, 0.0), "fmi2SetupExperiment", a);
        } else if (!strcmp(cmd, "enter")) {
            Inst *in = find_inst(a);
            check(in->fmu->EnterInitializationMode(in->c), "fmi2EnterInitializationMode", a);
        } else if (!strcmp(cmd, "exit")) {
            Inst *in = find_inst(a);
            check(in->fmu->ExitInitializationMode(in->c), "fmi2ExitInitializationMode", a);
        } else if (!strcmp(cmd, "real")) {
            Inst *in = find_inst(a);
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(b, NULL, 10);
            fmi2Real v = strtod(c, NULL);
            check(in->fmu->SetReal(in->c, &vr, 1, &v), "fmi2SetReal", a);
        } else if (!strcmp(cmd, "get") || !strcmp(cmd, "tryget")) {
            Inst *in = find_inst(a);
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(b, NULL, 10);
            fmi2Real v = 0.0;
            fmi2Status s = in->fmu->GetReal(in->c, &vr, 1, &v);
            if (cmd[0] == 'g') {
                check(s, "fmi2GetReal", a);
                printf("get %s %s %.17g\n", a, b, v);
            } else if (s == fmi2OK) {
                printf("tryget %s %s status %d %.17g\n", a, b, (int)s, v);
            } else {
                printf("tryget %s %s status %d\n", a, b, (int)s);
            }
        } else if (!strcmp(cmd, "tryreal")) {
            Inst *in = find_inst(a);
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(b, NULL, 10);
            fmi2Real v = strtod(c, NULL);
            printf("tryreal %s %s status %d\n", a, b, (int)in->fmu->SetReal(in->c, &vr, 1, &v));
        } else if (!strcmp(cmd, "reset")) {
            Inst *in = find_inst(a);
            check(in->fmu->Reset(in->c), "fmi2Reset", a);
        } else if (!strcmp(cmd, "int")) {
            Inst *in = find_inst(a);
            fmi2ValueReference vr = (fmi2ValueReference)strtoul(b, NULL, 10);
            fmi2Integer v = (fmi2Integer)strtol(c, NULL, 10);
            check(in->fmu->SetInteger(in->c, &vr, 1, &v), "fmi2SetInteger", a);
        } else if (!strcmp(cmd, "conn")) {
            conns[nconn++] = (Conn){find_inst(a), find_inst(c), (fmi2ValueReference)strtoul(b, NULL, 10),
                                    (fmi2ValueReference)strtoul(d, NULL, 10)};
        } else if (!strcmp(cmd, "step")) order[norder++] = find_inst(a);
        else if (!strcmp(cmd, "out")) outs[nout++] = (Out){find_inst(a), (fmi2ValueReference)strtoul(b, NULL, 10)};
        else if (!strcmp(cmd, "run")) cmd_run(strtol(a, NULL, 10), strtod(b, NULL));
        else if (!strcmp(cmd, "rewind")) step_k = strtol(a, NULL, 10);
        else if (!strcmp(cmd, "save")) {
            Inst *in = find_inst(a);
            if (in->state) check(in->fmu->FreeFMUstate(in->c, &in->state), "fmi2FreeFMUstate", a);
            check(in->fmu->GetFMUstate(in->c, &in->state), "fmi2GetFMUstate", a);
        } else if (!strcmp(cmd, "restore")) {
            Inst *in = find_inst(a);
            check(in->fmu->SetFMUstate(in->c, in->state), "fmi2SetFMUstate", a);
        } else if (!strcmp(cmd, "serialize")) {
            Inst *in = find_inst(a);
            size_t size = 0;
            check(in->fmu->SerializedFMUstateSize(in->c, in->state, &size), "fmi2SerializedFMUstateSize", a);
            fmi2Byte *bytes = malloc(size ? size : 1);
            check(in->fmu->SerializeFMUstate(in->c, in->state, bytes, size), "fmi2SerializeFMUstate", a);
            check(in->fmu->FreeFMUstate(in->c, &in->state), "fmi2FreeFMUstate", a);
            in->state = NULL;
            check(in->fmu->DeSerializeFMUstate(in->c, bytes, size, &in->state), "fmi2DeSerializeFMUstate", a);
            free(bytes);
            printf("serialized %s %zu bytes\n", a, size);
        } else if (!strcmp(cmd, "savefile")) cmd_savefile(a, b);
        else if (!strcmp(cmd, "loadfile")) cmd_loadfile(a, b, 1);
        else if (!strcmp(cmd, "tryload")) printf("tryload %s status %d\n", a, (int)cmd_loadfile(a, b, 0));
        else if (!strcmp(cmd, "tryset")) {
            Inst *in = find_inst(a), *src = find_inst(b);
            printf("tryset %s status %d\n", a, (int)in->fmu->SetFMUstate(in->c, src->state));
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
