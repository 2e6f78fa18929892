"""jaxik: differentiable JAX kinematics for character animation."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("jaxik")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"
