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
from piezo_ilc.service.learning.config import DEFAULT_GAIN_RATIO, LearningConfig, rolloff_forgetting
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
    IncompleteCycleCoverage,
    LearningError,
    MalformedTrial,
    NonFiniteData,
    StateMismatch,
    TooFewDistinctAngles,
)
from piezo_ilc.service.learning.fit import (
    FitResult,
    NormalEquations,
    dense_least_squares,
    design_matrix,
)
from piezo_ilc.service.learning.learner import Learner, LearningOutcome, VoltageLimit
from piezo_ilc.service.learning.metrics import TrialMetrics, trend_deviation, trial_metrics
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
    "DEFAULT_SHEAR_GAIN",
    "DEFAULT_STEP_SIZE",
    "DEFAULT_VOLTAGE_MAX",
    "BasisFamily",
    "ConfigurationError",
    "ConstantBasis",
    "DesignError",
    "FitResult",
    "FourierBasis",
    "IllConditioned",
    "IncompleteCycleCoverage",
    "Learner",
    "LearningConfig",
    "LearningError",
    "LearningOutcome",
    "LearningState",
    "MalformedTrial",
    "NonFiniteData",
    "NormalEquations",
    "PeriodicRBFBasis",
    "SlopeBasis",
    "StateMismatch",
    "TooFewDistinctAngles",
    "TrialMetrics",
    "VoltageLimit",
    "WaveformDesign",
    "WaveformTables",
    "delta_functions",
    "dense_least_squares",
    "design_matrix",
    "nominal_tables",
    "nominal_volts",
    "parameter_names",
    "rolloff_forgetting",
    "trend_deviation",
    "trial_metrics",
    "unit_delta",
    "unit_delta_slope",
]
