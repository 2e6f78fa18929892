"""How jaxik's batch and edit programs are compiled: on XLA:CPU with the classic emitters.

A batch process pays every program it needs at start-up, and on a library the compilations
are a large part of the run (three FK programs are about 3 s of a 15 s `batch fk`); the first
`jaxik.edit` of a rig waits on its whole-body IK program, whose compile and run both take
less with the classic emitters (benchmarks/RESULTS.md, "Start-up").
XLA:CPU's fusion emitters (the default in recent jaxlibs) compile each fusion through a
longer MLIR pipeline; the classic emitters give the same IEEE arithmetic, fused differently.
Measured (jax 0.10.2, 2-core CPU, FK of 4,096 frames of the shared rigs): compile 1.17-1.29 s
against 0.74-0.80 s, run time the same or better, the positions bit-identical.

The option is passed per program (`jax.jit(compiler_options=...)`), not through `XLA_FLAGS`,
so a user's own programs are untouched, and a jaxlib that lacks it only raises a
`JaxRuntimeError` at the first compile (an unknown flag in `XLA_FLAGS` aborts the process), on
which the program compiles without it.
"""

from __future__ import annotations

import functools
import os

__all__ = ["jit", "filter_jit", "cpu_options", "CPU_OPTIONS"]

CPU_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@functools.cache
def cpu_options() -> dict | None:
    """`CPU_OPTIONS` where they apply: the default backend is the CPU and `XLA_FLAGS` does not
    choose the emitters itself (the user's choice wins)."""
    import jax

    flags = os.environ.get("XLA_FLAGS", "")
    if jax.default_backend() != "cpu" or "xla_cpu_use_fusion_emitters" in flags:
        return None
    return dict(CPU_OPTIONS)


def _unknown_option(e: Exception) -> bool:
    return "No such compile option" in str(e)


def jit(fn, options: dict | None = None, **kwargs):
    """`jax.jit(fn, **kwargs)` compiled with `options` (default `cpu_options()`); a jaxlib
    that does not know them compiles without them (found at the first call, no trial
    program, so the compilation count stays the job's own)."""
    import jax

    options = cpu_options() if options is None else options
    plain = jax.jit(fn, **kwargs)
    if not options:
        return plain
    chosen = [jax.jit(fn, compiler_options=options, **kwargs)]

    @functools.wraps(fn)
    def call(*args, **kw):
        from ._concrete import traced  # lazily, as this module imports JAX

        if traced(args, kw):  # inside a transformation: options are for top-level jits only
            return plain(*args, **kw)
        try:
            return chosen[0](*args, **kw)
        except Exception as e:  # JaxRuntimeError, raised before anything ran
            if chosen[0] is plain or not _unknown_option(e):
                raise
            chosen[0] = plain
            return plain(*args, **kw)

    return call


class _Static:
    """The non-array part of a call's arguments, hashable (a static argument of `jax.jit`)."""

    def __init__(self, tree):
        import jax

        self.tree = tree
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        self.key = (treedef, tuple(leaves))

    def __hash__(self) -> int:
        return hash(self.key)

    def __eq__(self, other) -> bool:
        return isinstance(other, _Static) and self.key == other.key


def filter_jit(fn, options: dict | None = None):
    """`equinox.filter_jit(fn)` compiled with `options` as `jit` does: every array in the
    arguments is traced, everything else (ints, floats, modules' static fields) is static.
    The result must be a pytree of arrays."""
    import equinox as eqx

    def inner(dynamic, static):
        args, kwargs = eqx.combine(dynamic, static.tree)
        return fn(*args, **kwargs)

    inner.__name__ = inner.__qualname__ = fn.__name__  # the name JAX's logs give the program

    compiled = []  # made at the first call: choosing the options starts JAX's backend

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if not compiled:
            compiled.append(jit(inner, options, static_argnums=1))
        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        return compiled[0](dynamic, _Static(static))

    return call
