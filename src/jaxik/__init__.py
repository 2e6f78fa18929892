"""jaxik: differentiable JAX kinematics for character animation.

Everything a newcomer needs is one hop from here: the classes (`Skeleton`, `Pose`, `Motion`,
`Character`, `Mesh`, ...), the verbs (`fk`, `solve`, `solve_clip`, `edit`, `skin`,
`load_bvh`, ...) and the namespaces, one per concept (`jaxik.solvers`, `jaxik.editing`,
`jaxik.bspline`, `jaxik.skinning`, `jaxik.io`, `jaxik.quat`, `jaxik.ground`,
`jaxik.examples`; `jaxik.viz` and `jaxik.batch` are imported on first use, since they load
matplotlib and the batch engine).

`jaxik.fk` is the FK function, which hides the module `jaxik/fk.py` of the same name; every
public name of that module is here too (`fk_pose`, `compose_pose`, `fk_serial`,
`fk_matrices`, `world_positions`, `Transforms`, `SCAN_DEPTH`, `CHUNK_BONE_FRAMES`), and
`from jaxik.fk import ...` still reads the module. docs/architecture.md maps the modules.
"""

from importlib import import_module

from . import _cache
from . import bspline as bspline
from . import editing as editing
from . import examples as examples
from . import ground as ground
from . import io as io
from . import quat as quat
from . import skinning as skinning
from . import solvers as solvers
from ._version import __version__ as __version__
from .bspline import BSpline as BSpline
from .bspline import MultilevelBSpline as MultilevelBSpline
from .bspline import fit_multilevel as fit_multilevel
from .bspline import fit_quasi_interpolant as fit_quasi_interpolant
from .editing import DisplacementLayer as DisplacementLayer
from .editing import Keyframes as Keyframes
from .editing import Lock as Lock
from .editing import Pin as Pin
from .editing import Reach as Reach
from .editing import apply_layers as apply_layers
from .editing import detect_contacts as detect_contacts
from .editing import edit as edit
from .examples import default_character as default_character
from .fk import CHUNK_BONE_FRAMES as CHUNK_BONE_FRAMES
from .fk import SCAN_DEPTH as SCAN_DEPTH
from .fk import Transforms as Transforms
from .fk import compose_pose as compose_pose
from .fk import fk as fk
from .fk import fk_matrices as fk_matrices
from .fk import fk_pose as fk_pose
from .fk import fk_serial as fk_serial
from .fk import world_positions as world_positions
from .ground import estimate_up as estimate_up
from .io import load_bvh as load_bvh
from .io import load_character as load_character
from .io import load_gltf as load_gltf
from .io import load_ikf as load_ikf
from .io import load_ikm as load_ikm
from .io import load_layer as load_layer
from .io import load_mesh as load_mesh
from .io import save_bvh as save_bvh
from .io import save_character as save_character
from .io import save_gltf as save_gltf
from .io import save_ikf as save_ikf
from .io import save_ikm as save_ikm
from .io import save_layer as save_layer
from .io import save_mesh as save_mesh
from .mesh import Character as Character
from .mesh import Mesh as Mesh
from .mesh import capsules as capsules
from .pose import Motion as Motion
from .pose import Pose as Pose
from .rootframe import RootFrame as RootFrame
from .rootframe import moving_root as moving_root
from .skeleton import Skeleton as Skeleton
from .skinning import skin as skin
from .solvers import OrientationTarget as OrientationTarget
from .solvers import PositionTarget as PositionTarget
from .solvers import Problem as Problem
from .solvers import solve as solve
from .solvers import solve_clip as solve_clip
from .solvers import solve_limb as solve_limb

# the public names: `from jaxik import *`, and the set tests/test_traced.py runs both traced
# and untraced (the lazy namespaces are public too, but are not loaded by `import *`)
__all__ = [
    "__version__",
    "bspline",
    "editing",
    "examples",
    "ground",
    "io",
    "quat",
    "skinning",
    "solvers",
    "apply_layers",
    "BSpline",
    "capsules",
    "Character",
    "CHUNK_BONE_FRAMES",
    "compose_pose",
    "default_character",
    "detect_contacts",
    "DisplacementLayer",
    "edit",
    "estimate_up",
    "fit_multilevel",
    "fit_quasi_interpolant",
    "fk",
    "fk_matrices",
    "fk_pose",
    "fk_serial",
    "Keyframes",
    "load_bvh",
    "load_character",
    "load_gltf",
    "load_ikf",
    "load_ikm",
    "load_layer",
    "load_mesh",
    "Lock",
    "Mesh",
    "Motion",
    "moving_root",
    "MultilevelBSpline",
    "OrientationTarget",
    "Pin",
    "Pose",
    "PositionTarget",
    "Problem",
    "Reach",
    "RootFrame",
    "save_bvh",
    "save_character",
    "save_gltf",
    "save_ikf",
    "save_ikm",
    "save_layer",
    "save_mesh",
    "SCAN_DEPTH",
    "Skeleton",
    "skin",
    "solve",
    "solve_clip",
    "solve_limb",
    "Transforms",
    "world_positions",
]

# compiled programs are kept on disk from the first one on (`jaxik._cache`: a mere import
# writes nothing; JAXIK_COMPILATION_CACHE=off leaves JAX as it is)
_cache.install()

# Loaded on first use: `viz` imports matplotlib, `batch`, `demo`, `cli` and `studio` the
# applications.
_LAZY = ("viz", "demo", "cli", "batch", "studio")


def __getattr__(name: str):
    if name in _LAZY:
        return import_module(f".{name}", __name__)
    raise AttributeError(f"module 'jaxik' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_LAZY])
