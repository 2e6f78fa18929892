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

`filter_jit` (the edit's programs) also keeps each program as an executable in the persistent
cache, which a later process loads without tracing it (`jaxik._cache`).
"""

from __future__ import annotations

import functools
import os

__all__ = ["jit", "filter_jit", "cpu_options", "device_array", "CPU_OPTIONS"]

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


def device_array(x, dtype):
    """`x` (numpy, or a number) as a device array of `dtype`, converted on the host:
    `jnp.asarray(x, dtype)` of a numpy array is an eager op, a program of its own per shape,
    compiled again in every process."""
    import jax
    import numpy as np

    return jax.device_put(np.asarray(x, dtype))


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


def filter_jit(fn, options: dict | None = None, *, keep: bool = True):
    """`equinox.filter_jit(fn)` compiled with `options` as `jit` does: every array in the
    arguments is traced, everything else (ints, floats, modules' static fields) is static.
    The result must be a pytree of arrays.

    With `keep` (for a module-level jaxik function that closes over nothing) each program is kept
    in the persistent cache as an executable (`jaxik._cache.save_program`): a later process
    loads it without tracing or lowering, which for the edit's IK take longer than loading.
    Calls under a transformation (`grad`, `vmap`, an outer `jit`) trace as usual."""
    import equinox as eqx

    def inner(dynamic, static):
        args, kwargs = eqx.combine(dynamic, static.tree)
        return fn(*args, **kwargs)

    inner.__name__ = inner.__qualname__ = fn.__name__  # the name JAX's logs give the program

    compiled = []  # made at the first call: choosing the options starts JAX's backend
    # a key holds jaxik's source, not a closure's cells or another package's code
    module = getattr(fn, "__module__", None) or ""
    keep = keep and not getattr(fn, "__closure__", None) and module.split(".")[0] == "jaxik"
    programs: dict = {}  # this process's: (static part, array tree, shapes) -> _Program

    @functools.wraps(fn)
    def call(*args, **kwargs):
        import jax

        from ._concrete import traced

        dynamic, static = eqx.partition((args, kwargs), eqx.is_array)
        if keep and not jax.config.jax_disable_jit and not traced(dynamic):
            leaves, tree = jax.tree_util.tree_flatten(dynamic)
            shapes = tuple(
                (x.shape, str(x.dtype), bool(getattr(x, "weak_type", False))) for x in leaves
            )
            wanted = (_Static(static), tree, shapes, jax.config.jax_enable_x64)
            program = programs.get(wanted)
            if program is None:
                program = programs[wanted] = _Program.make(fn, options, wanted, leaves)
            out = program(leaves)
            if out is not _NOT_RUN:
                return out
        if not compiled:
            compiled.append(jit(inner, options, static_argnums=1))
        return compiled[0](dynamic, _Static(static))

    return call


_NOT_RUN = object()


class _Program:
    """One program of a kept `filter_jit`: a compiled executable over the flat arrays, and the
    tree its outputs make; loaded from the persistent cache where it is there, else traced,
    compiled and kept."""

    def __init__(self, compiled, out_tree, loaded: str | None = None):
        self.compiled, self.out_tree = compiled, out_tree
        self.loaded = loaded  # the key it was loaded from, until its first run succeeds

    @classmethod
    def make(cls, fn, options, wanted, leaves) -> _Program:
        from . import _cache

        static, tree, shapes, _ = wanted
        name = f"{fn.__module__}.{fn.__qualname__}"
        key = None
        if _cache.keeps_programs():
            key = _cache.program_key(name, (static.key, tree, shapes, options or cpu_options()))
        loaded = None if key is None else _cache.load_program(key)
        if loaded is not None:
            return cls(*loaded, key)
        compiled, out_tree, targets, fresh = _compile_flat(
            fn, options, static.tree, tree, leaves, key
        )
        if key is not None and fresh:
            _cache.save_program(key, compiled, out_tree, targets)
        return cls(compiled, out_tree)

    def __call__(self, leaves):
        import jax

        if self.compiled is None:
            return _NOT_RUN
        try:
            outs = self.compiled(*leaves)
            if self.loaded is not None:
                # a loaded program's first run is waited for: an executable that lacks its
                # code fails as it starts, and is then dropped and traced again
                jax.block_until_ready(outs)
        except (TypeError, ValueError):  # arrays this executable does not take (a sharding)
            return _NOT_RUN
        except jax.errors.JaxRuntimeError as e:
            if self.loaded is None or "not found" not in str(e):
                raise
            from . import _cache

            _cache.drop_program(self.loaded)
            self.compiled = self.loaded = None
            return _NOT_RUN
        self.loaded = None
        return jax.tree_util.tree_unflatten(self.out_tree, outs)


# An XLA option at its default value: a compile that names it has another key in JAX's cache
# and compiles the same program
_FRESH_OPTION = {"xla_embed_ir_in_executable": False}


def _compile_flat(fn, options, static_tree, tree, leaves, key):
    """`fn` traced and compiled over the flat array leaves of its arguments (with `options`
    where this jaxlib knows them): `(compiled, output tree, custom calls, fresh)`, the custom
    calls read only where the program is to be kept (under `key`), `fresh` whether XLA
    compiled it in this process.

    An executable JAX loaded from its own cache serialises without its code (it would load
    and then fail to run), so it cannot be kept. Where one is to be kept and JAX's cache had
    it (jaxik changed since it was kept, as an upgrade does, while the program did not), it
    is compiled once more, under `_FRESH_OPTION`: that compile is kept, and later processes
    load it instead of tracing, lowering and loading from JAX's cache every time."""
    import equinox as eqx
    import jax

    from . import _cache

    out_tree = []

    def flat(*xs):
        args, kwargs = eqx.combine(jax.tree_util.tree_unflatten(tree, xs), static_tree)
        outs, treedef = jax.tree_util.tree_flatten(fn(*args, **kwargs))
        out_tree.append(treedef)
        return outs

    flat.__name__ = flat.__qualname__ = fn.__name__
    options = cpu_options() if options is None else options
    lowered = jax.jit(flat).lower(*leaves)
    loads = _cache.retrievals()
    try:
        compiled = lowered.compile(options) if options else lowered.compile()
    except Exception as e:  # JaxRuntimeError: a jaxlib without the options
        if not options or not _unknown_option(e):
            raise
        options = None
        compiled = lowered.compile()
    fresh = _cache.retrievals() == loads
    if key and not fresh:
        loads = _cache.retrievals()
        try:
            again = lowered.compile({**(options or {}), **_FRESH_OPTION})
        except Exception as e:  # a jaxlib without the option: the loaded one serves
            if not _unknown_option(e):
                raise
        else:
            if _cache.retrievals() == loads:
                compiled, fresh = again, True
    targets = _custom_calls(lowered.compiler_ir("stablehlo").operation) if key else set()
    return compiled, out_tree[-1], targets, fresh


def _custom_calls(op) -> set[str]:
    """The targets of the custom calls in a StableHLO module (a walk: printing it as text
    takes several times longer)."""
    found = set()
    for region in op.regions:
        for block in region.blocks:
            for inner in block.operations:
                inner = inner.operation
                if inner.name == "stablehlo.custom_call":
                    found.add(str(inner.attributes["call_target_name"]).strip('"'))
                found |= _custom_calls(inner)
    return found
