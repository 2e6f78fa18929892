"""Starting the studio: the document, the viser server, the view and the background compile."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ._document import Document
from ._files import UPLOAD_LIMIT, read_character
from ._model import StudioError

__all__ = ["LOCAL", "serve"]

LOCAL = "127.0.0.1"


def serve(
    path: str | Path | None = None,
    *,
    host: str = LOCAL,
    port: int = 8080,
    out: str | Path = "jaxik-studio",
    state_file: str | Path | None = None,
    upload_limit: int = UPLOAD_LIMIT,
    warm_up: bool = True,
    block: bool = True,
    log=None,
):
    """Open `path` (default: the built-in character) in the studio at `http://host:port`.

    **Arguments:** `host`: the address to bind (loopback unless given; any other address
    lets other machines edit the document and prints a warning); `port` (the next free one
    is taken when it is busy); `out`: the folder exports go to; `state_file`: a JSON file
    rewritten with the document's state after every change (for scripts and tests);
    `upload_limit` in bytes; `warm_up`: compile the live IK in the background at once;
    `block`: serve until interrupted (else return the view at once).

    **Returns:** the `StudioView` (its `server`, `doc` and `scene`).
    """
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    try:
        import viser
    except ImportError:
        raise StudioError("jaxik studio needs viser: pip install 'jaxik[studio]'") from None
    from ._view import StudioView

    if path is None:
        from ..examples import default_character

        doc = Document(default_character(), "built-in walker")
    else:
        doc = Document(read_character(path), str(path))
    if host != LOCAL:
        log(
            f"jaxik studio: warning: serving on {host}, not {LOCAL}: anyone who can reach "
            "this address can view and edit the document and write exports"
        )
    server = viser.ViserServer(host=host, port=int(port), label="jaxik studio", verbose=False)
    view = StudioView(server, doc, out, upload_limit=upload_limit, state_file=state_file)
    if warm_up:
        view.warm_up()
    else:
        view.note = "ready (the live IK compiles on the first drag)"
        view.show_status()
    log(
        f"jaxik studio: open http://{LOCAL if host in ('0.0.0.0', LOCAL) else host}:"
        f"{server.get_port()}  (exports in {Path(out).resolve()}; Ctrl-C stops)"
    )
    if not block:
        return view
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return view
