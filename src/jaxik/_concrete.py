"""Host decisions refused under a trace, with a message that says what to do instead.

Some public functions decide from the values of their arrays (which axis is up, which bone
carries the motion, how many contact ranges a clip has): under `jit`, `grad` or `vmap` those
values do not exist, and an answer made without them would differ from the eager one. Such a
function calls `require_concrete` first, so a traced call fails at once, naming the function
and the way out, instead of deep inside numpy.
"""

from __future__ import annotations

import jax


def traced(*trees) -> bool:
    """Whether any array leaf of `trees` is a tracer (inside `jit`, `grad`, `vmap`)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves(trees))


def require_concrete(function: str, reads: str, instead: str, *trees) -> None:
    """ValueError when `trees` hold traced arrays: `function` reads `reads` from their values;
    `instead` says what the caller can do (call it outside, pass an argument)."""
    if traced(*trees):
        raise ValueError(
            f"{function} reads {reads} from the values of its arrays, which are traced here "
            f"(inside jit, grad or vmap): {instead}"
        )
