"""The run configuration: one frozen dataclass per stage, assembled from one TOML file.

Each stage's parameters are declared next to the code that uses them (``acquisition/planning.py`` holds
``PlanParams``, ...) with :func:`pipeline.params.param`; this module only assembles them. Without a file
the run config is ``data/configs/default.toml`` (the synthetic breast MRI job); ``data/configs/phantom.toml``
is the paper's phantom (the paper experiment's default). A key a file leaves out takes the parameter's own
default, which is the paper phantom's set-up, not default.toml's (README, Configuration).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from acquisition.contact import ContactParams
from acquisition.faults import FaultParams
from acquisition.placement import PlacementParams
from acquisition.planning import PlanParams
from acquisition.reachability import ReachabilityParams
from acquisition.saip import SaipParams
from acquisition.scan_loop import ScanParams
from acquisition.scene import SceneParams
from acquisition.servo import ServoParams
from acquisition.tissue_models import TissueParams
from acquisition.trajectory import TrajectoryParams
from acquisition.ultrasound import UltrasoundParams
from pipeline.experiment import ExperimentParams
from pipeline.params import build, load_toml, param, section
from reconstruction.reconstruct import ReconstructParams
from registration.register import RegisterParams

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
DEFAULT_CONFIG = DATA_DIR / "configs" / "default.toml"
PHANTOM_CONFIG = DATA_DIR / "configs" / "phantom.toml"


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs; sections are added by the stages."""

    seed: int = param(0, lo=0, hi=2**63 - 1, doc="seed of every numpy.random.Generator in the run")
    tissue: TissueParams = section(TissueParams)
    plan: PlanParams = section(PlanParams)
    placement: PlacementParams = section(PlacementParams)
    ultrasound: UltrasoundParams = section(UltrasoundParams)
    servo: ServoParams = section(ServoParams)
    trajectory: TrajectoryParams = section(TrajectoryParams)
    scan: ScanParams = section(ScanParams)
    faults: FaultParams = section(FaultParams)
    reachability: ReachabilityParams = section(ReachabilityParams)
    experiment: ExperimentParams = section(ExperimentParams)
    register: RegisterParams = section(RegisterParams)
    saip: SaipParams = section(SaipParams)
    contact: ContactParams = section(ContactParams)
    scene: SceneParams = section(SceneParams)
    reconstruct: ReconstructParams = section(ReconstructParams)


def load_config(path: str | Path | None = None) -> RunConfig:
    """Load and validate a run config (``None``: the built-in default)."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    return build(RunConfig, load_toml(path), source=str(path))
