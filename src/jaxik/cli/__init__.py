"""The `jaxik` command line (`main`, the `jaxik` entry point).

    jaxik info FILE                  bone tree, frames, fps, up axis, height, channel orders
    jaxik fk FILE --frame N          world positions of every bone (a table, or --json)
    jaxik convert IN OUT             between .bvh, .ikf (+ .ikm) and .gltf/.glb
    jaxik render IN -o OUT.png|.gif  a filmstrip or animation of the skeleton (--mesh)
    jaxik edit IN.bvh -o OUT.bvh --reach RightHand@120=x,y,z [--pin LeftFoot@30:60]
                                     [--keep-contacts] [--lock Spine] [--plot curves.png]
    jaxik demo [--out DIR]           the main job on the built-in character
    jaxik batch fk IN_DIR OUT_DIR    world positions of every clip of a library (.npz)

Layout: `_common.py` holds what commands share (`CLIError`, the file loader `load`, the x64
switch); each command module (`_inspect.py`: info, fk; `_files.py`: convert, render;
`_edit.py`: edit, demo) has `add_parser(subparsers)` adding its commands, each with a
`run(args) -> int`; `_main.py` builds the one parser from them and runs `main`. Commands import
`_common`, never each other or `_main`. Adding a command: add it to a module's `add_parser` (or
write a module with one and list it in `_main.COMMAND_MODULES`).

A user error (bad file, bad option value) is raised as `CLIError`, `OSError` or `ValueError`
(`BVHError` is one): `main` prints it as one line `jaxik: error: ...` on stderr and returns 2,
never a traceback.
"""

from ._common import CLIError as CLIError
from ._main import main as main

__all__ = ["main", "CLIError"]
