"""The precision-motion-stage case study: simulator (and a second, Hammerstein stage:
:data:`STAGES`), letter-'r' target, the paper's problem, each stage's trained models
LM/NL1/NL2, the three initial inputs, the paper's study (settings, jobs, the rules that judge
its findings and the paper's hypothesis; :mod:`jaxilc.reproduce` writes its files) and
tuning on the letter (:func:`tune_letter`; :mod:`jaxilc.tune_letter` writes its files).

Examples:
    >>> import jaxilc.stage as stage
    >>> truth, model = stage.load_model("nl2"), stage.load_model("lm")
    >>> u0 = stage.initial_input("constant_velocity")
"""

from jaxilc.stage._data import COVERAGE as COVERAGE
from jaxilc.stage._data import FAMILIES as FAMILIES
from jaxilc.stage._data import HELD_OUT as HELD_OUT
from jaxilc.stage._data import TRAINED as TRAINED
from jaxilc.stage._inputs import INITIAL_INPUTS as INITIAL_INPUTS
from jaxilc.stage._inputs import initial_input as initial_input
from jaxilc.stage._models import MODELS as MODELS
from jaxilc.stage._models import PAIRS_ALONG as PAIRS_ALONG
from jaxilc.stage._models import WINDOWS as WINDOWS
from jaxilc.stage._models import TrainingSettings as TrainingSettings
from jaxilc.stage._models import errors_along as errors_along
from jaxilc.stage._models import load_jacobian as load_jacobian
from jaxilc.stage._models import load_mlp as load_mlp
from jaxilc.stage._models import load_model as load_model
from jaxilc.stage._models import sigma_table as sigma_table
from jaxilc.stage._models import train_models as train_models
from jaxilc.stage._paper import COMPARE_C as COMPARE_C
from jaxilc.stage._paper import FULL as FULL
from jaxilc.stage._paper import HYPOTHESIS as HYPOTHESIS
from jaxilc.stage._paper import QUICK as QUICK
from jaxilc.stage._paper import TRUTHS as TRUTHS
from jaxilc.stage._paper import Settings as Settings
from jaxilc.stage._paper import Studies as Studies
from jaxilc.stage._paper import c_verdict as c_verdict
from jaxilc.stage._paper import check_settings as check_settings
from jaxilc.stage._paper import findings as findings
from jaxilc.stage._paper import hypothesis as hypothesis
from jaxilc.stage._paper import machine as machine
from jaxilc.stage._paper import run_studies as run_studies
from jaxilc.stage._paper import study as study
from jaxilc.stage._simulator import DT as DT
from jaxilc.stage._simulator import StageParams as StageParams
from jaxilc.stage._simulator import simulator as simulator
from jaxilc.stage._stages import STAGES as STAGES
from jaxilc.stage._stages import hammerstein as hammerstein
from jaxilc.stage._stages import plant as plant
from jaxilc.stage._stages import weights_dir as weights_dir
from jaxilc.stage._target import TARGET_ROUNDING as TARGET_ROUNDING
from jaxilc.stage._target import TARGET_SCALE as TARGET_SCALE
from jaxilc.stage._target import WORKSPACE as WORKSPACE
from jaxilc.stage._target import letter_r as letter_r
from jaxilc.stage._target import problem as problem
from jaxilc.stage._target import round_corners as round_corners
from jaxilc.stage._target import target as target
from jaxilc.stage._tuning import TUNED as TUNED
from jaxilc.stage._tuning import TuneSettings as TuneSettings
from jaxilc.stage._tuning import check_tune_settings as check_tune_settings
from jaxilc.stage._tuning import tune_letter as tune_letter
