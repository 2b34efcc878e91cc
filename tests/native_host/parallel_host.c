/* Several FMUs instantiated at the same moment from different threads (issue 12): each loader copy must start
 * Python once for the process, not race another copy doing the same.
 *
 *   parallel_host DIR ID GUID [DIR ID GUID ...]
 *
 * One thread per FMU: dlopen DIR/binaries/linux64/ID.so, fmi2Instantiate, initialise, 1000 steps of 1 ms,
 * fmi2FreeInstance; prints "ID ok" (or what failed). Exit status 0 when every FMU ran, else 3. */
#include <dlfcn.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi2Functions.h"

#define MAXF 16

typedef struct {
    const char *dir, *id, *guid;
    int ok;
} Job;

static pthread_barrier_t start;

static void logger(fmi2ComponentEnvironment env, fmi2String inst, fmi2Status status, fmi2String cat,
                   fmi2String msg, ...) {
    (void)env, (void)cat;
    printf("LOG %s %d %s\n", inst, (int)status, msg);
}

static void *run(void *arg) {
    Job *j = arg;
    char path[4096], uri[4200];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", j->dir, j->id);
    snprintf(uri, sizeof uri, "file://%s/resources", j->dir);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    pthread_barrier_wait(&start);
    if (!h) {
        printf("%s dlopen: %s\n", j->id, dlerror());
        return NULL;
    }
    fmi2InstantiateTYPE *inst = (fmi2InstantiateTYPE *)dlsym(h, "fmi2Instantiate");
    fmi2SetupExperimentTYPE *setup = (fmi2SetupExperimentTYPE *)dlsym(h, "fmi2SetupExperiment");
    fmi2EnterInitializationModeTYPE *enter = (fmi2EnterInitializationModeTYPE *)dlsym(h, "fmi2EnterInitializationMode");
    fmi2ExitInitializationModeTYPE *exit_ = (fmi2ExitInitializationModeTYPE *)dlsym(h, "fmi2ExitInitializationMode");
    fmi2DoStepTYPE *step = (fmi2DoStepTYPE *)dlsym(h, "fmi2DoStep");
    fmi2FreeInstanceTYPE *freei = (fmi2FreeInstanceTYPE *)dlsym(h, "fmi2FreeInstance");
    static const fmi2CallbackFunctions cb = {logger, calloc, free, NULL, NULL};
    fmi2Component c = inst(j->id, fmi2CoSimulation, j->guid, uri, &cb, fmi2False, fmi2False);
    if (!c) {
        printf("%s NULL\n", j->id);
        return NULL;
    }
    int bad = setup(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) != fmi2OK;
    bad += enter(c) != fmi2OK;
    bad += exit_(c) != fmi2OK;
    for (int k = 0; k < 1000 && !bad; k++) bad += step(c, k * 1e-3, 1e-3, fmi2True) != fmi2OK;
    freei(c);
    if (bad) printf("%s failed\n", j->id);
    else printf("%s ok\n", j->id);
    j->ok = !bad;
    return NULL;
}

int main(int argc, char **argv) {
    int n = (argc - 1) / 3;
    if (n < 1 || n > MAXF || (argc - 1) % 3) {
        fprintf(stderr, "usage: %s DIR ID GUID [DIR ID GUID ...]\n", argv[0]);
        return 2;
    }
    Job jobs[MAXF];
    pthread_t t[MAXF];
    pthread_barrier_init(&start, NULL, (unsigned)n);
    for (int i = 0; i < n; i++) {
        jobs[i] = (Job){argv[1 + 3 * i], argv[2 + 3 * i], argv[3 + 3 * i], 0};
        pthread_create(&t[i], NULL, run, &jobs[i]);
    }
    int all = 1;
    for (int i = 0; i < n; i++) {
        pthread_join(t[i], NULL);
        all &= jobs[i].ok;
    }
    fflush(stdout);
    return all ? 0 : 3;
}
