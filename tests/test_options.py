"""Every public function or class with options rejects an unknown keyword, naming it."""

import pytest

from analysis.design import design_sweep
from analysis.stiffness import global_stiffness_index
from analysis.workspace import workspace_analysis
from cpppms_ocp import CpppmsModel, Params
from cpppms_ocp.allocation import Allocator
from cpppms_ocp.executor import make_executor
from cpppms_ocp.references import make_reference
from mpc import PDController, SlidingModeController, simulate
from mpc.export import export_controller
from mpc.montecarlo import run_montecarlo
from mpc.nmpc import NMPCController
from mpc.study import StudyConfig

MODEL = CpppmsModel()
REF = make_reference("nod")

CALLS = {
    "Params": lambda: Params(bogus_option=1),
    "Params.replace": lambda: Params().replace(bogus_option=1),
    "Allocator realtime": lambda: Allocator(MODEL, "realtime", bogus_option=1),
    "Allocator qp": lambda: Allocator(MODEL, "qp", bogus_option=1),
    "Allocator nlp": lambda: Allocator(MODEL, "nlp", bogus_option=1),
    "SlidingModeController": lambda: SlidingModeController(MODEL, bogus_option=1),
    "PDController": lambda: PDController(MODEL, bogus_option=1),
    "NMPCController": lambda: NMPCController(MODEL, bogus_option=1),
    "simulate": lambda: simulate(MODEL, None, REF, bogus_option=1),
    "make_reference": lambda: make_reference("nod", bogus_option=1),
    "StudyConfig.from_dict": lambda: StudyConfig.from_dict({"study": {"bogus_option": 1}}),
    "global_stiffness_index": lambda: global_stiffness_index(Params(), bogus_option=1),
    "design_sweep": lambda: design_sweep(bogus_option=1),
    "workspace_analysis": lambda: workspace_analysis(MODEL, bogus_option=1),
    "export_controller": lambda: export_controller("pd", "/tmp/never", bogus_option=1),
    "make_executor": lambda: make_executor(bogus_option=1),
    "run_montecarlo": lambda: run_montecarlo({}, 1, "/tmp/never", bogus_option=1),
}


@pytest.mark.parametrize("name", list(CALLS))
def test_unknown_keyword_is_rejected_by_name(name):
    with pytest.raises((TypeError, ValueError), match="bogus_option"):
        CALLS[name]()
