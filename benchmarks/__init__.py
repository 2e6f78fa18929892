"""jaxik's benchmarks (`python -m benchmarks.NAME`).

They time compilation as a user's first run pays it: jaxik keeps compiled programs on disk by
default, which would turn a benchmark's second run into cache loads, so here that cache is off
unless the environment says otherwise (`bench_compile` sets it per process it starts, and
`bench_batch` hands its runs a cache folder of their own where it times one).
"""

import os

os.environ.setdefault("JAXIK_COMPILATION_CACHE", "off")
