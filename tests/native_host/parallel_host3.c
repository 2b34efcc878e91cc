/* Several FMI 3.0 FMUs instantiated at the same moment from different threads (issue 23, as parallel_host.c for
 * FMI 2.0): each loader copy must start Python once for the process, not race another copy doing the same.
 *
 *   parallel_host3 DIR ID TOKEN [DIR ID TOKEN ...]
 *
 * One thread per FMU: dlopen DIR/binaries/x86_64-linux/ID.so, fmi3InstantiateCoSimulation, initialise, 1000 steps
 * of 1 ms, fmi3FreeInstance; prints "ID ok" (or what failed). Exit status 0 when every FMU ran, else 3. */
#include <dlfcn.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include "fmi3Functions.h"

#define MAXF 16

typedef struct {
    const char *dir, *id, *token;
    int ok;
} Job;

static pthread_barrier_t start;

static void log_message(fmi3InstanceEnvironment env, fmi3Status status, fmi3String cat, fmi3String msg) {
    (void)cat;
    printf("LOG %s %d %s\n", ((const Job *)env)->id, (int)status, msg);
}

#define FN(h, name) ((name##TYPE *)dlsym(h, #name))

static void *run(void *arg) {
    Job *j = arg;
    char path[4096], resources[4200];
    snprintf(path, sizeof path, "%s/binaries/x86_64-linux/%s.so", j->dir, j->id);
    snprintf(resources, sizeof resources, "%s/resources/", j->dir);
    void *h = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    pthread_barrier_wait(&start);
    if (!h) {
        printf("%s dlopen: %s\n", j->id, dlerror());
        return NULL;
    }
    fmi3Instance c = FN(h, fmi3InstantiateCoSimulation)(j->id, j->token, resources, fmi3False, fmi3False, fmi3False,
                                                         fmi3False, NULL, 0, j, log_message, NULL);
    if (!c) {
        printf("%s NULL\n", j->id);
        return NULL;
    }
    int bad = FN(h, fmi3EnterInitializationMode)(c, fmi3False, 0.0, 0.0, fmi3False, 0.0) != fmi3OK;
    bad += FN(h, fmi3ExitInitializationMode)(c) != fmi3OK;
    fmi3DoStepTYPE *step = FN(h, fmi3DoStep);
    for (int k = 0; k < 1000 && !bad; k++) {
        fmi3Boolean event, terminate, early;
        fmi3Float64 last;
        bad += step(c, k * 1e-3, 1e-3, fmi3True, &event, &terminate, &early, &last) != fmi3OK;
    }
    FN(h, fmi3FreeInstance)(c);
    if (bad) printf("%s failed\n", j->id);
    else printf("%s ok\n", j->id);
    j->ok = !bad;
    return NULL;
}

int main(int argc, char **argv) {
    int n = (argc - 1) / 3;
    if (n < 1 || n > MAXF || (argc - 1) % 3) {
        fprintf(stderr, "usage: %s DIR ID TOKEN [DIR ID TOKEN ...]\n", argv[0]);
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
