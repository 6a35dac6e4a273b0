"""α-domain learning core: walking waveforms, basis families, streaming fit, update law.

Pure numpy/scipy: no I/O, no asyncio. Method: Aarnoudse et al., Mechatronics 94 (2023)
103016. See docs/learning.md.
"""

from piezo_ilc.service.learning.basis import (
    BasisFamily,
    ConstantBasis,
    FourierBasis,
    PeriodicRBFBasis,
    SlopeBasis,
    parameter_names,
)
from piezo_ilc.service.learning.config import (
    DEFAULT_GAIN_RATIO,
    DEFAULT_MIN_SAMPLES_PER_PARAMETER,
    DEFAULT_NOISE_GAIN_LIMIT,
    LearningConfig,
    rolloff_forgetting,
)
from piezo_ilc.service.learning.delta import delta_functions, unit_delta, unit_delta_slope
from piezo_ilc.service.learning.design import (
    DEFAULT_SHEAR_GAIN,
    DEFAULT_STEP_SIZE,
    DEFAULT_VOLTAGE_MAX,
    WaveformDesign,
)
from piezo_ilc.service.learning.errors import (
    ConfigurationError,
    DesignError,
    IllConditioned,
    ImplausibleTrial,
    IncompleteCycleCoverage,
    InvalidTimeColumn,
    LearningError,
    MalformedTrial,
    NonFiniteData,
    NonMonotonicAngle,
    StateMismatch,
    TooFewDistinctAngles,
    TooFewSamples,
)
from piezo_ilc.service.learning.fit import (
    FitResult,
    NormalEquations,
    dense_least_squares,
    design_matrix,
)
from piezo_ilc.service.learning.knots import blended_output, knot_weights
from piezo_ilc.service.learning.learner import Learner, LearningOutcome, VoltageLimit
from piezo_ilc.service.learning.metrics import (
    TrialMetrics,
    tracking_error,
    trend_deviation,
    trial_metrics,
)
from piezo_ilc.service.learning.rate_learner import (
    FrequencyMetrics,
    KnotTables,
    KnotUpdate,
    KnotVoltageLimit,
    RateAwareLearner,
    RateAwareOutcome,
    minimum_trial_cycles,
)
from piezo_ilc.service.learning.rate_model import (
    Knot,
    RateAwareConfig,
    RateAwareState,
    SingleTableState,
    migrate_single_table,
)
from piezo_ilc.service.learning.samples import TrialSamples, step_frequency, trial_samples
from piezo_ilc.service.learning.state import LearningState
from piezo_ilc.service.learning.tables import (
    CHANNELS,
    DAC_FULL_SCALE,
    WaveformTables,
    nominal_tables,
    nominal_volts,
)

__all__ = [
    "CHANNELS",
    "DAC_FULL_SCALE",
    "DEFAULT_GAIN_RATIO",
    "DEFAULT_MIN_SAMPLES_PER_PARAMETER",
    "DEFAULT_NOISE_GAIN_LIMIT",
    "DEFAULT_SHEAR_GAIN",
    "DEFAULT_STEP_SIZE",
    "DEFAULT_VOLTAGE_MAX",
    "BasisFamily",
    "ConfigurationError",
    "ConstantBasis",
    "DesignError",
    "FitResult",
    "FourierBasis",
    "FrequencyMetrics",
    "IllConditioned",
    "ImplausibleTrial",
    "IncompleteCycleCoverage",
    "InvalidTimeColumn",
    "Knot",
    "KnotTables",
    "KnotUpdate",
    "KnotVoltageLimit",
    "Learner",
    "LearningConfig",
    "LearningError",
    "LearningOutcome",
    "LearningState",
    "MalformedTrial",
    "NonFiniteData",
    "NonMonotonicAngle",
    "NormalEquations",
    "PeriodicRBFBasis",
    "RateAwareConfig",
    "RateAwareLearner",
    "RateAwareOutcome",
    "RateAwareState",
    "SingleTableState",
    "SlopeBasis",
    "StateMismatch",
    "TooFewDistinctAngles",
    "TooFewSamples",
    "TrialMetrics",
    "TrialSamples",
    "VoltageLimit",
    "WaveformDesign",
    "WaveformTables",
    "blended_output",
    "delta_functions",
    "dense_least_squares",
    "design_matrix",
    "knot_weights",
    "migrate_single_table",
    "minimum_trial_cycles",
    "nominal_tables",
    "nominal_volts",
    "parameter_names",
    "rolloff_forgetting",
    "step_frequency",
    "tracking_error",
    "trend_deviation",
    "trial_metrics",
    "trial_samples",
    "unit_delta",
    "unit_delta_slope",
]
