/* The FMI 3.0 variant's forwarding table (included by fmu_loader.c when HLTST_LOADER_FMI3 is defined):
 * every function of fmi3FunctionTypes.h, in its order; pythonfmu3 0.3.4's binary exports exactly these. */
#ifndef HLTST_FMU_LOADER_FMI3_H
#define HLTST_FMU_LOADER_FMI3_H

#include "fmi3Functions.h"

typedef struct {
    fmi3GetVersionTYPE *GetVersion;
    fmi3SetDebugLoggingTYPE *SetDebugLogging;
    fmi3InstantiateModelExchangeTYPE *InstantiateModelExchange;
    fmi3InstantiateCoSimulationTYPE *InstantiateCoSimulation;
    fmi3InstantiateScheduledExecutionTYPE *InstantiateScheduledExecution;
    fmi3FreeInstanceTYPE *FreeInstance;
    fmi3EnterInitializationModeTYPE *EnterInitializationMode;
    fmi3ExitInitializationModeTYPE *ExitInitializationMode;
    fmi3EnterEventModeTYPE *EnterEventMode;
    fmi3TerminateTYPE *Terminate;
    fmi3ResetTYPE *Reset;
    fmi3GetFloat32TYPE *GetFloat32;
    fmi3GetFloat64TYPE *GetFloat64;
    fmi3GetInt8TYPE *GetInt8;
    fmi3GetUInt8TYPE *GetUInt8;
    fmi3GetInt16TYPE *GetInt16;
    fmi3GetUInt16TYPE *GetUInt16;
    fmi3GetInt32TYPE *GetInt32;
    fmi3GetUInt32TYPE *GetUInt32;
    fmi3GetInt64TYPE *GetInt64;
    fmi3GetUInt64TYPE *GetUInt64;
    fmi3GetBooleanTYPE *GetBoolean;
    fmi3GetStringTYPE *GetString;
    fmi3GetBinaryTYPE *GetBinary;
    fmi3GetClockTYPE *GetClock;
    fmi3SetFloat32TYPE *SetFloat32;
    fmi3SetFloat64TYPE *SetFloat64;
    fmi3SetInt8TYPE *SetInt8;
    fmi3SetUInt8TYPE *SetUInt8;
    fmi3SetInt16TYPE *SetInt16;
    fmi3SetUInt16TYPE *SetUInt16;
    fmi3SetInt32TYPE *SetInt32;
    fmi3SetUInt32TYPE *SetUInt32;
    fmi3SetInt64TYPE *SetInt64;
    fmi3SetUInt64TYPE *SetUInt64;
    fmi3SetBooleanTYPE *SetBoolean;
    fmi3SetStringTYPE *SetString;
    fmi3SetBinaryTYPE *SetBinary;
    fmi3SetClockTYPE *SetClock;
    fmi3GetNumberOfVariableDependenciesTYPE *GetNumberOfVariableDependencies;
    fmi3GetVariableDependenciesTYPE *GetVariableDependencies;
    fmi3GetFMUStateTYPE *GetFMUState;
    fmi3SetFMUStateTYPE *SetFMUState;
    fmi3FreeFMUStateTYPE *FreeFMUState;
    fmi3SerializedFMUStateSizeTYPE *SerializedFMUStateSize;
    fmi3SerializeFMUStateTYPE *SerializeFMUState;
    fmi3DeserializeFMUStateTYPE *DeserializeFMUState;
    fmi3GetDirectionalDerivativeTYPE *GetDirectionalDerivative;
    fmi3GetAdjointDerivativeTYPE *GetAdjointDerivative;
    fmi3EnterConfigurationModeTYPE *EnterConfigurationMode;
    fmi3ExitConfigurationModeTYPE *ExitConfigurationMode;
    fmi3GetIntervalDecimalTYPE *GetIntervalDecimal;
    fmi3GetIntervalFractionTYPE *GetIntervalFraction;
    fmi3GetShiftDecimalTYPE *GetShiftDecimal;
    fmi3GetShiftFractionTYPE *GetShiftFraction;
    fmi3SetIntervalDecimalTYPE *SetIntervalDecimal;
    fmi3SetIntervalFractionTYPE *SetIntervalFraction;
    fmi3SetShiftDecimalTYPE *SetShiftDecimal;
    fmi3SetShiftFractionTYPE *SetShiftFraction;
    fmi3EvaluateDiscreteStatesTYPE *EvaluateDiscreteStates;
    fmi3UpdateDiscreteStatesTYPE *UpdateDiscreteStates;
    fmi3EnterContinuousTimeModeTYPE *EnterContinuousTimeMode;
    fmi3CompletedIntegratorStepTYPE *CompletedIntegratorStep;
    fmi3SetTimeTYPE *SetTime;
    fmi3SetContinuousStatesTYPE *SetContinuousStates;
    fmi3GetContinuousStateDerivativesTYPE *GetContinuousStateDerivatives;
    fmi3GetEventIndicatorsTYPE *GetEventIndicators;
    fmi3GetContinuousStatesTYPE *GetContinuousStates;
    fmi3GetNominalsOfContinuousStatesTYPE *GetNominalsOfContinuousStates;
    fmi3GetNumberOfEventIndicatorsTYPE *GetNumberOfEventIndicators;
    fmi3GetNumberOfContinuousStatesTYPE *GetNumberOfContinuousStates;
    fmi3EnterStepModeTYPE *EnterStepMode;
    fmi3GetOutputDerivativesTYPE *GetOutputDerivatives;
    fmi3DoStepTYPE *DoStep;
    fmi3ActivateModelPartitionTYPE *ActivateModelPartition;
} Forward;

static const char *const FORWARD_NAMES[] = {
    "fmi3GetVersion", "fmi3SetDebugLogging", "fmi3InstantiateModelExchange", "fmi3InstantiateCoSimulation",
    "fmi3InstantiateScheduledExecution", "fmi3FreeInstance", "fmi3EnterInitializationMode",
    "fmi3ExitInitializationMode", "fmi3EnterEventMode", "fmi3Terminate", "fmi3Reset", "fmi3GetFloat32",
    "fmi3GetFloat64", "fmi3GetInt8", "fmi3GetUInt8", "fmi3GetInt16", "fmi3GetUInt16", "fmi3GetInt32", "fmi3GetUInt32",
    "fmi3GetInt64", "fmi3GetUInt64", "fmi3GetBoolean", "fmi3GetString", "fmi3GetBinary", "fmi3GetClock",
    "fmi3SetFloat32", "fmi3SetFloat64", "fmi3SetInt8", "fmi3SetUInt8", "fmi3SetInt16", "fmi3SetUInt16",
    "fmi3SetInt32", "fmi3SetUInt32", "fmi3SetInt64", "fmi3SetUInt64", "fmi3SetBoolean", "fmi3SetString",
    "fmi3SetBinary", "fmi3SetClock", "fmi3GetNumberOfVariableDependencies", "fmi3GetVariableDependencies",
    "fmi3GetFMUState", "fmi3SetFMUState", "fmi3FreeFMUState", "fmi3SerializedFMUStateSize", "fmi3SerializeFMUState",
    "fmi3DeserializeFMUState", "fmi3GetDirectionalDerivative", "fmi3GetAdjointDerivative",
    "fmi3EnterConfigurationMode", "fmi3ExitConfigurationMode", "fmi3GetIntervalDecimal", "fmi3GetIntervalFraction",
    "fmi3GetShiftDecimal", "fmi3GetShiftFraction", "fmi3SetIntervalDecimal", "fmi3SetIntervalFraction",
    "fmi3SetShiftDecimal", "fmi3SetShiftFraction", "fmi3EvaluateDiscreteStates", "fmi3UpdateDiscreteStates",
    "fmi3EnterContinuousTimeMode", "fmi3CompletedIntegratorStep", "fmi3SetTime", "fmi3SetContinuousStates",
    "fmi3GetContinuousStateDerivatives", "fmi3GetEventIndicators", "fmi3GetContinuousStates",
    "fmi3GetNominalsOfContinuousStates", "fmi3GetNumberOfEventIndicators", "fmi3GetNumberOfContinuousStates",
    "fmi3EnterStepMode", "fmi3GetOutputDerivatives", "fmi3DoStep", "fmi3ActivateModelPartition",
};

#endif
