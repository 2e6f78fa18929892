"""jaxik: differentiable JAX kinematics for character animation."""

from importlib.metadata import PackageNotFoundError, version

from . import quat as quat
from . import solvers as solvers
from .fk import Transforms as Transforms
from .fk import fk as fk
from .fk import fk_matrices as fk_matrices
from .fk import fk_serial as fk_serial
from .fk import world_positions as world_positions
from .pose import Motion as Motion
from .pose import Pose as Pose
from .skeleton import Skeleton as Skeleton

try:
    __version__ = version("jaxik")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
