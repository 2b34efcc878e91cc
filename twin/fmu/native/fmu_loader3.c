/* The FMI 3.0 variant of the native loader: each FMI 3.0 FMU's binaries/x86_64-linux/<modelIdentifier>.so and,
 * cross-compiled with MinGW-w64 like the FMI 2.0 one (fmu_loader_win32.c is its Windows half here too), its
 * binaries/x86_64-windows/<modelIdentifier>.dll, forwarding to pythonfmu3's DLL (<modelIdentifier>.pythonfmu.dll,
 * which imports the Python C API from python3.dll, as pythonfmu's does).
 *
 * The same loader as fmu_loader.c (included below with HLTST_LOADER_FMI3 defined: its Python lookup, checks,
 * messages and exit handling, unchanged), forwarding every FMI 3.0 function (fmu_loader_fmi3.h) to pythonfmu3's
 * binary, kept beside this one as <modelIdentifier>.pythonfmu.so. pythonfmu3 0.3.4 holds its interpreter in the
 * same static std::shared_ptr as pythonfmu 0.7 and exports the same finalizePythonInterpreter(), so the atexit
 * handler of fmu_loader.c releases it once here too (no abort at exit).
 *
 * What differs from FMI 2.0: the instantiate functions (three, with a message callback of four arguments instead
 * of a printf-like logger) and fmi3GetVersion. The FMU state functions wrap and check states as the FMI 2.0 ones do
 * (fmu_loader.c's registry, the instantiation token in place of the GUID); everything else is forwarded as is.
 */
#define HLTST_LOADER_FMI3
#include "fmu_loader.c"

#ifdef _WIN32
#define EXPORT __declspec(dllexport)
#else
#define EXPORT __attribute__((visibility("default")))
#endif

/* Every call but a value Get: the buffered Sets passed on first, the read cache's epoch ended before and after
 * (fmu_loader.c, "values one at a time"). */
#define FWD(name, inst, ...)                                            \
    do {                                                                \
        Instance *in_ = (Instance *)(inst);                             \
        if (!in_ || !g_fwd.name) return fmi3Error;                      \
        fmi3Status pre_ = before_call(in_);                             \
        if (pre_ > fmi3Warning) return pre_;                            \
        fmi3Status st_ = g_fwd.name(in_->c, ##__VA_ARGS__);             \
        return after_call(in_, st_, pre_);                              \
    } while (0)

/* A value Get of another type than Float64: the buffered Sets passed on first; the cache stays valid. */
#define FWD_READ(name, inst, ...)                                       \
    do {                                                                \
        Instance *in_ = (Instance *)(inst);                             \
        if (!in_ || !g_fwd.name) return fmi3Error;                      \
        fmi3Status pre_ = before_read(in_);                             \
        if (pre_ > fmi3Warning) return pre_;                            \
        in_->depth++;                                                   \
        fmi3Status st_ = g_fwd.name(in_->c, ##__VA_ARGS__);             \
        in_->depth--;                                                   \
        return worse(st_, pre_);                                        \
    } while (0)

EXPORT const char *fmi3GetVersion(void) { return fmi3Version; }

/* Python started and pythonfmu3's binary loaded (as fmi2Instantiate does it); on failure the message goes to the
 * host's logMessage callback (or stderr without one) and the caller returns NULL. */
static int ready_for_instance(fmi3String instanceName, fmi3InstanceEnvironment env, fmi3LogMessageCallback log) {
    char msg[MSG_MAX];
    msg[0] = '\0';
    lock(&g_lock);
    /* several FMUs' loaders may start Python at once from different threads: see fmi2Instantiate */
    int first = g_pythonfmu == NULL;
    HOST_LOCK_T held = first ? host_lock() : HOST_LOCK_NONE;
    int rc = ensure_ready(msg, sizeof msg);
    if (first) host_unlock(held);
    unlock(&g_lock);
    if (rc != 0) {
        (void)instanceName;
        if (log)
            log(env, fmi3Error, "logStatusError", msg);
        else
            fprintf(stderr, "%s\n", msg);
    }
    return rc;
}

/* The host's handle of pythonfmu3's new instance `c` (NULL: none, and pythonfmu3's freed when out of memory). */
static Instance *handle_of(fmi3Instance c, fmi3String name, fmi3String token, fmi3LogMessageCallback log,
                           fmi3InstanceEnvironment env) {
    if (!c) return NULL;
    Instance *in = remember_instance(c, name, token, log, env);
    if (!in) {
        g_fwd.FreeInstance(c);
        if (log) log(env, fmi3Error, "logStatusError", "fmi3Instantiate: out of memory");
    }
    return in;
}

EXPORT fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                                fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                                fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                                const fmi3ValueReference requiredIntermediateVariables[],
                                                size_t nRequiredIntermediateVariables,
                                                fmi3InstanceEnvironment instanceEnvironment,
                                                fmi3LogMessageCallback logMessage,
                                                fmi3IntermediateUpdateCallback intermediateUpdate) {
    if (ready_for_instance(instanceName, instanceEnvironment, logMessage) != 0) return NULL;
    fmi3Instance c = g_fwd.InstantiateCoSimulation(instanceName, instantiationToken, resourcePath, visible,
                                                   loggingOn, eventModeUsed, earlyReturnAllowed,
                                                   requiredIntermediateVariables, nRequiredIntermediateVariables,
                                                   instanceEnvironment, logMessage, intermediateUpdate);
    Instance *in = handle_of(c, instanceName, instantiationToken, logMessage, instanceEnvironment);
    if (in) in->step_after_init = !eventModeUsed; /* ExitInitializationMode enters Step Mode */
    return (fmi3Instance)in;
}

EXPORT fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                                 fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                                 fmi3InstanceEnvironment instanceEnvironment,
                                                 fmi3LogMessageCallback logMessage) {
    if (ready_for_instance(instanceName, instanceEnvironment, logMessage) != 0) return NULL;
    fmi3Instance c = g_fwd.InstantiateModelExchange(instanceName, instantiationToken, resourcePath, visible,
                                                    loggingOn, instanceEnvironment, logMessage);
    return (fmi3Instance)handle_of(c, instanceName, instantiationToken, logMessage, instanceEnvironment);
}

EXPORT fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                                      fmi3String resourcePath, fmi3Boolean visible,
                                                      fmi3Boolean loggingOn,
                                                      fmi3InstanceEnvironment instanceEnvironment,
                                                      fmi3LogMessageCallback logMessage,
                                                      fmi3ClockUpdateCallback clockUpdate,
                                                      fmi3LockPreemptionCallback lockPreemption,
                                                      fmi3UnlockPreemptionCallback unlockPreemption) {
    if (ready_for_instance(instanceName, instanceEnvironment, logMessage) != 0) return NULL;
    fmi3Instance c = g_fwd.InstantiateScheduledExecution(instanceName, instantiationToken, resourcePath, visible,
                                                         loggingOn, instanceEnvironment, logMessage, clockUpdate,
                                                         lockPreemption, unlockPreemption);
    return (fmi3Instance)handle_of(c, instanceName, instantiationToken, logMessage, instanceEnvironment);
}

EXPORT void fmi3FreeInstance(fmi3Instance instance) {
    Instance *in = (Instance *)instance;
    if (!in) return;
    print_stats(in);
    fmi3Instance inner = in->c;
    forget_instance(in); /* buffered Sets are dropped: nothing can read them any more */
    if (inner && g_fwd.FreeInstance) g_fwd.FreeInstance(inner);
}

/* ---- every other FMI 3.0 function: forwarded (generated from fmi3FunctionTypes.h, in its order) ------------- */

EXPORT fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                                      const fmi3String categories[]) {
    FWD(SetDebugLogging, instance, loggingOn, nCategories, categories);
}
EXPORT fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined,
                                              fmi3Float64 tolerance, fmi3Float64 startTime,
                                              fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    if (instance) ((Instance *)instance)->stepping = 0;
    FWD(EnterInitializationMode, instance, toleranceDefined, tolerance, startTime, stopTimeDefined, stopTime);
}
/* Step Mode begins (a co-simulation instance without event mode, FMI 3.0 §4.2) ... */
static fmi3Status into_step_mode(Instance *in, fmi3Status st) {
    in->stepping = st <= fmi3Warning;
    return st;
}
EXPORT fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    Instance *in = (Instance *)instance;
    if (!in || !g_fwd.ExitInitializationMode) return fmi3Error;
    fmi3Status pre = before_call(in);
    if (pre > fmi3Warning) return pre;
    fmi3Status st = after_call(in, g_fwd.ExitInitializationMode(in->c), pre);
    return in->step_after_init ? into_step_mode(in, st) : st;
}
/* ... and ends (Event Mode, Configuration Mode, Terminate, Reset; or any status above Warning, after_call) */
#define LEAVE_STEP_MODE(instance) do { if (instance) ((Instance *)(instance))->stepping = 0; } while (0)
EXPORT fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    LEAVE_STEP_MODE(instance);
    FWD(EnterEventMode, instance);
}
EXPORT fmi3Status fmi3Terminate(fmi3Instance instance) {
    LEAVE_STEP_MODE(instance);
    FWD(Terminate, instance);
}
EXPORT fmi3Status fmi3Reset(fmi3Instance instance) {
    LEAVE_STEP_MODE(instance);
    FWD(Reset, instance);
}
EXPORT fmi3Status fmi3GetFloat32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                 size_t nValueReferences, fmi3Float32 values[], size_t nValues) {
    FWD_READ(GetFloat32, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                 size_t nValueReferences, fmi3Float64 values[], size_t nValues) {
    if (nValues == nValueReferences) { /* scalars: through the read cache */
        if (!instance || !g_fwd.GetFloat64) return fmi3Error;
        return get_reals((Instance *)instance, valueReferences, nValueReferences, values);
    }
    FWD_READ(GetFloat64, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                              size_t nValueReferences, fmi3Int8 values[], size_t nValues) {
    FWD_READ(GetInt8, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetUInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3UInt8 values[], size_t nValues) {
    FWD_READ(GetUInt8, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Int16 values[], size_t nValues) {
    FWD_READ(GetInt16, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetUInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt16 values[], size_t nValues) {
    FWD_READ(GetUInt16, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Int32 values[], size_t nValues) {
    FWD_READ(GetInt32, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetUInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt32 values[], size_t nValues) {
    FWD_READ(GetUInt32, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Int64 values[], size_t nValues) {
    FWD_READ(GetInt64, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetUInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 values[], size_t nValues) {
    FWD_READ(GetUInt64, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                 size_t nValueReferences, fmi3Boolean values[], size_t nValues) {
    FWD_READ(GetBoolean, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetString(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3String values[], size_t nValues) {
    FWD_READ(GetString, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    FWD_READ(GetBinary, instance, valueReferences, nValueReferences, valueSizes, values, nValues);
}
EXPORT fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Clock values[]) {
    FWD(GetClock, instance, valueReferences, nValueReferences, values);
}
EXPORT fmi3Status fmi3SetFloat32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                 size_t nValueReferences, const fmi3Float32 values[], size_t nValues) {
    FWD(SetFloat32, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                 size_t nValueReferences, const fmi3Float64 values[], size_t nValues) {
    if (nValues == nValueReferences) { /* scalars: buffered when their references were accepted before */
        if (!instance || !g_fwd.SetFloat64) return fmi3Error;
        return set_reals((Instance *)instance, valueReferences, nValueReferences, values);
    }
    FWD(SetFloat64, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                              size_t nValueReferences, const fmi3Int8 values[], size_t nValues) {
    FWD(SetInt8, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetUInt8(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3UInt8 values[], size_t nValues) {
    FWD(SetUInt8, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Int16 values[], size_t nValues) {
    FWD(SetInt16, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetUInt16(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt16 values[], size_t nValues) {
    FWD(SetUInt16, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Int32 values[], size_t nValues) {
    FWD(SetInt32, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetUInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt32 values[], size_t nValues) {
    FWD(SetUInt32, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Int64 values[], size_t nValues) {
    FWD(SetInt64, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetUInt64(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 values[], size_t nValues) {
    FWD(SetUInt64, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetBoolean(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                 size_t nValueReferences, const fmi3Boolean values[], size_t nValues) {
    FWD(SetBoolean, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetString(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3String values[], size_t nValues) {
    FWD(SetString, instance, valueReferences, nValueReferences, values, nValues);
}
EXPORT fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const size_t valueSizes[], const fmi3Binary values[],
                                size_t nValues) {
    FWD(SetBinary, instance, valueReferences, nValueReferences, valueSizes, values, nValues);
}
EXPORT fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Clock values[]) {
    FWD(SetClock, instance, valueReferences, nValueReferences, values);
}
EXPORT fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                                      size_t* nDependencies) {
    FWD(GetNumberOfVariableDependencies, instance, valueReference, nDependencies);
}
EXPORT fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                              size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                              size_t elementIndicesOfIndependents[],
                                              fmi3DependencyKind dependencyKinds[], size_t nDependencies) {
    FWD(GetVariableDependencies, instance, dependent, elementIndicesOfDependent, independents,
        elementIndicesOfIndependents, dependencyKinds, nDependencies);
}
/* FMU states, as fmu_loader.c does it for FMI 2.0: pythonfmu3's fmi3FMUState is a Python object (and a Python
 * exception in its state calls makes it free the instance and return fmi3Fatal); the host gets a State (registered
 * in fmu_loader.c) that wraps it and names the instance's instantiation token. A pointer this binary did not hand
 * out, a state of another instantiation token, or serialised bytes whose header line does not check (another FMU
 * or build, damaged or truncated) are refused here with fmi3Error and a message; Python never sees them. */
static fmi3Status get_fmu_state(Instance *me, fmi3FMUState *FMUState) {
    State *w = NULL;
    if (*FMUState) { /* FMI 3.0: a non-NULL *FMUState is a state to overwrite */
        w = registered_state(*FMUState);
        if (!w) return refuse(me, "fmi3GetFMUState: the state to overwrite was not created by this FMU");
    }
    fmi3FMUState inner = NULL;
    fmi3Status st = g_fwd.GetFMUState(me->c, &inner);
    if (st > fmi3Warning || !inner) return st > fmi3Warning ? st : fmi3Error;
    if (w) {
        fmi3FMUState old = w->inner;
        w->inner = inner;
        snprintf(w->guid, sizeof w->guid, "%s", me->guid);
        if (old) g_fwd.FreeFMUState(me->c, &old);
    } else if (!(*FMUState = wrap_state(inner, me->guid))) {
        g_fwd.FreeFMUState(me->c, &inner);
        return refuse(me, "fmi3GetFMUState: out of memory");
    }
    return st;
}
static fmi3Status set_fmu_state(Instance *me, fmi3FMUState FMUState) {
    State *w = registered_state(FMUState);
    if (!w) return refuse(me, "fmi3SetFMUState: not a state of this FMU (it was not created by this FMU's "
                              "fmi3GetFMUState or fmi3DeserializeFMUState)");
    if (strcmp(w->guid, me->guid) != 0)
        return refuse(me, "fmi3SetFMUState: state of another build: its instantiation token is %s, this "
                          "instance's is %s", w->guid, me->guid);
    return g_fwd.SetFMUState(me->c, w->inner);
}
static fmi3Status free_fmu_state(Instance *me, fmi3FMUState *FMUState) {
    State *w = unregister_state(*FMUState);
    if (!w) return refuse(me, "fmi3FreeFMUState: not a state of this FMU");
    fmi3Status st = w->inner ? g_fwd.FreeFMUState(me->c, &w->inner) : fmi3OK;
    free(w);
    *FMUState = NULL;
    return st;
}
static fmi3Status state_size(Instance *me, fmi3FMUState FMUState, size_t *size) {
    State *w = registered_state(FMUState);
    if (!w) return refuse(me, "fmi3SerializedFMUStateSize: not a state of this FMU");
    return g_fwd.SerializedFMUStateSize(me->c, w->inner, size);
}
static fmi3Status serialize_state(Instance *me, fmi3FMUState FMUState, fmi3Byte serializedState[], size_t size) {
    State *w = registered_state(FMUState);
    if (!w) return refuse(me, "fmi3SerializeFMUState: not a state of this FMU");
    return g_fwd.SerializeFMUState(me->c, w->inner, serializedState, size);
}
static fmi3Status deserialize_state(Instance *me, const fmi3Byte serializedState[], size_t size,
                                    fmi3FMUState *FMUState) {
    char why[512];
    if (check_state_bytes(me->guid, serializedState, size, why, sizeof why) != 0)
        return refuse(me, "fmi3DeserializeFMUState: %s", why);
    fmi3FMUState inner = NULL;
    fmi3Status st = g_fwd.DeserializeFMUState(me->c, serializedState, size, &inner);
    if (st > fmi3Warning || !inner) return st > fmi3Warning ? st : fmi3Error;
    if (!(*FMUState = wrap_state(inner, me->guid))) {
        g_fwd.FreeFMUState(me->c, &inner);
        return refuse(me, "fmi3DeserializeFMUState: out of memory");
    }
    return st;
}
/* A state call on a registered instance (a handle this binary did not hand out: fmi3Error), wrapped in
 * before_call / after_call like every other call. */
#define STATE_CALL(expr)                                                \
    do {                                                                \
        Instance *me = registered_instance(instance);                   \
        if (!me) return fmi3Error;                                      \
        fmi3Status pre_ = before_call(me);                              \
        if (pre_ > fmi3Warning) return pre_;                            \
        return after_call(me, (expr), pre_);                            \
    } while (0)

EXPORT fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState* FMUState) {
    if (!g_fwd.GetFMUState || !g_fwd.FreeFMUState || !FMUState) return fmi3Error;
    STATE_CALL(get_fmu_state(me, FMUState));
}
EXPORT fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    if (!g_fwd.SetFMUState) return fmi3Error;
    STATE_CALL(set_fmu_state(me, FMUState));
}
EXPORT fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState* FMUState) {
    if (!g_fwd.FreeFMUState) return fmi3Error;
    if (!FMUState || !*FMUState) return fmi3OK;
    STATE_CALL(free_fmu_state(me, FMUState));
}
EXPORT fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t* size) {
    if (!g_fwd.SerializedFMUStateSize) return fmi3Error;
    STATE_CALL(state_size(me, FMUState, size));
}
EXPORT fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                        size_t size) {
    if (!g_fwd.SerializeFMUState) return fmi3Error;
    STATE_CALL(serialize_state(me, FMUState, serializedState, size));
}
EXPORT fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                          fmi3FMUState* FMUState) {
    if (!g_fwd.DeserializeFMUState || !g_fwd.FreeFMUState || !FMUState) return fmi3Error;
    STATE_CALL(deserialize_state(me, serializedState, size, FMUState));
}
EXPORT fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                               size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                               const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                               size_t nSensitivity) {
    FWD(GetDirectionalDerivative, instance, unknowns, nUnknowns, knowns, nKnowns, seed, nSeed, sensitivity,
        nSensitivity);
}
EXPORT fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[],
                                           size_t nUnknowns, const fmi3ValueReference knowns[], size_t nKnowns,
                                           const fmi3Float64 seed[], size_t nSeed, fmi3Float64 sensitivity[],
                                           size_t nSensitivity) {
    FWD(GetAdjointDerivative, instance, unknowns, nUnknowns, knowns, nKnowns, seed, nSeed, sensitivity, nSensitivity);
}
EXPORT fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    LEAVE_STEP_MODE(instance);
    FWD(EnterConfigurationMode, instance);
}
EXPORT fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) { FWD(ExitConfigurationMode, instance); }
EXPORT fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                         size_t nValueReferences, fmi3Float64 intervals[],
                                         fmi3IntervalQualifier qualifiers[]) {
    FWD(GetIntervalDecimal, instance, valueReferences, nValueReferences, intervals, qualifiers);
}
EXPORT fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                          size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                          fmi3IntervalQualifier qualifiers[]) {
    FWD(GetIntervalFraction, instance, valueReferences, nValueReferences, counters, resolutions, qualifiers);
}
EXPORT fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                      size_t nValueReferences, fmi3Float64 shifts[]) {
    FWD(GetShiftDecimal, instance, valueReferences, nValueReferences, shifts);
}
EXPORT fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                       size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    FWD(GetShiftFraction, instance, valueReferences, nValueReferences, counters, resolutions);
}
EXPORT fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                         size_t nValueReferences, const fmi3Float64 intervals[]) {
    FWD(SetIntervalDecimal, instance, valueReferences, nValueReferences, intervals);
}
EXPORT fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                          size_t nValueReferences, const fmi3UInt64 counters[],
                                          const fmi3UInt64 resolutions[]) {
    FWD(SetIntervalFraction, instance, valueReferences, nValueReferences, counters, resolutions);
}
EXPORT fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                      size_t nValueReferences, const fmi3Float64 shifts[]) {
    FWD(SetShiftDecimal, instance, valueReferences, nValueReferences, shifts);
}
EXPORT fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                       size_t nValueReferences, const fmi3UInt64 counters[],
                                       const fmi3UInt64 resolutions[]) {
    FWD(SetShiftFraction, instance, valueReferences, nValueReferences, counters, resolutions);
}
EXPORT fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) { FWD(EvaluateDiscreteStates, instance); }
EXPORT fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean* discreteStatesNeedUpdate,
                                           fmi3Boolean* terminateSimulation,
                                           fmi3Boolean* nominalsOfContinuousStatesChanged,
                                           fmi3Boolean* valuesOfContinuousStatesChanged,
                                           fmi3Boolean* nextEventTimeDefined, fmi3Float64* nextEventTime) {
    FWD(UpdateDiscreteStates, instance, discreteStatesNeedUpdate, terminateSimulation,
        nominalsOfContinuousStatesChanged, valuesOfContinuousStatesChanged, nextEventTimeDefined, nextEventTime);
}
EXPORT fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) { FWD(EnterContinuousTimeMode, instance); }
EXPORT fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                              fmi3Boolean* enterEventMode, fmi3Boolean* terminateSimulation) {
    FWD(CompletedIntegratorStep, instance, noSetFMUStatePriorToCurrentPoint, enterEventMode, terminateSimulation);
}
EXPORT fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) { FWD(SetTime, instance, time); }
EXPORT fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                          size_t nContinuousStates) {
    FWD(SetContinuousStates, instance, continuousStates, nContinuousStates);
}
EXPORT fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                                    size_t nContinuousStates) {
    FWD(GetContinuousStateDerivatives, instance, derivatives, nContinuousStates);
}
EXPORT fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[],
                                         size_t nEventIndicators) {
    FWD(GetEventIndicators, instance, eventIndicators, nEventIndicators);
}
EXPORT fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[],
                                          size_t nContinuousStates) {
    FWD(GetContinuousStates, instance, continuousStates, nContinuousStates);
}
EXPORT fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[],
                                                    size_t nContinuousStates) {
    FWD(GetNominalsOfContinuousStates, instance, nominals, nContinuousStates);
}
EXPORT fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t* nEventIndicators) {
    FWD(GetNumberOfEventIndicators, instance, nEventIndicators);
}
EXPORT fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t* nContinuousStates) {
    FWD(GetNumberOfContinuousStates, instance, nContinuousStates);
}
EXPORT fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    Instance *in = (Instance *)instance;
    if (!in || !g_fwd.EnterStepMode) return fmi3Error;
    fmi3Status pre = before_call(in);
    if (pre > fmi3Warning) return pre;
    return into_step_mode(in, after_call(in, g_fwd.EnterStepMode(in->c), pre));
}
EXPORT fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                           size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                           size_t nValues) {
    FWD(GetOutputDerivatives, instance, valueReferences, nValueReferences, orders, values, nValues);
}
EXPORT fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                             fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                             fmi3Boolean* eventHandlingNeeded, fmi3Boolean* terminateSimulation,
                             fmi3Boolean* earlyReturn, fmi3Float64* lastSuccessfulTime) {
    FWD(DoStep, instance, currentCommunicationPoint, communicationStepSize, noSetFMUStatePriorToCurrentPoint,
        eventHandlingNeeded, terminateSimulation, earlyReturn, lastSuccessfulTime);
}
EXPORT fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                             fmi3Float64 activationTime) {
    FWD(ActivateModelPartition, instance, clockReference, activationTime);
}
