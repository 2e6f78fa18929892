"""Jobs over whole mocap libraries: `run(FK(), in_dir, out_dir)` is what `jaxik batch fk`
does, `run(Cleanup(), in_dir, out_dir)` what `jaxik batch cleanup` does (foot skate removed,
BVH out), `run(IK(skeleton), in_dir, out_dir)` what `jaxik batch ik` does (a skeleton fitted
to joint trajectories, BVH and residuals out).

The engine (`run`) finds every .bvh/.ikf/.gltf/.glb under a folder, splits the files between
processes, runs the job on each clip with few compilations, writes every output atomically,
records what is done in `manifest.json` (so `resume=True` skips it), never lets one bad file
stop the run (its path and message are in the summary) and ends with a `Summary`. It holds
the output folder's lock while it runs, stops in order on SIGTERM and SIGINT (`Stopped`), and
its `Summary` goes to JSON or JUnit XML with `write_report` and `write_junit`.
"""

from ._cleanup import Cleanup as Cleanup
from ._cleanup import CleanupResult as CleanupResult
from ._cleanup import cleanup_clip as cleanup_clip
from ._cleanup import foot_skate as foot_skate
from ._cleanup import plant_pins as plant_pins
from ._control import LockError as LockError
from ._control import Stopped as Stopped
from ._control import printable as printable
from ._control import timestamp as timestamp
from ._engine import Outcome as Outcome
from ._engine import Summary as Summary
from ._engine import compilations as compilations
from ._engine import distributed as distributed
from ._engine import plan as plan
from ._engine import run as run
from ._fk import FK as FK
from ._fk import fk_frames as fk_frames
from ._ik import IK as IK
from ._ik import Fit as Fit
from ._ik import FitWindow as FitWindow
from ._ik import IKResult as IKResult
from ._ik import fit_clip as fit_clip
from ._ik import initial_pose as initial_pose
from ._library import Clip as Clip
from ._library import Manifest as Manifest
from ._library import find_clips as find_clips
from ._library import output_name as output_name
from ._library import partition as partition
from ._reports import report_data as report_data
from ._reports import write_junit as write_junit
from ._reports import write_report as write_report
from ._stream import cleanup_stream as cleanup_stream
from ._trajectories import Trajectories as Trajectories
from ._trajectories import match_joints as match_joints
from ._trajectories import read_trajectories as read_trajectories

__all__ = [
    "run",
    "plan",
    "FK",
    "fk_frames",
    "Cleanup",
    "CleanupResult",
    "cleanup_clip",
    "cleanup_stream",
    "foot_skate",
    "plant_pins",
    "IK",
    "IKResult",
    "fit_clip",
    "Fit",
    "FitWindow",
    "initial_pose",
    "Trajectories",
    "read_trajectories",
    "match_joints",
    "Summary",
    "Outcome",
    "Clip",
    "Manifest",
    "find_clips",
    "partition",
    "output_name",
    "compilations",
    "distributed",
    "Stopped",
    "LockError",
    "write_report",
    "write_junit",
    "report_data",
    "printable",
    "timestamp",
]
