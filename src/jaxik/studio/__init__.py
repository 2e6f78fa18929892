"""`jaxik studio`: the paper's authoring tool as a local web application.

`Document` is the session (character, layers, IK targets, locks, selection, frame, undo
history), pure Python and testable without a browser; `serve` shows it in the browser through
viser (the optional extra `jaxik[studio]`), where the view only renders the document and
forwards events. docs/studio.md describes the interface.
"""

from ._document import Document
from ._files import EXPORTS, READS, UPLOAD_LIMIT, export, read_character, read_upload, safe_name
from ._model import Applied, Display, Layer, StudioError, Target

__all__ = [
    "Applied",
    "Display",
    "Document",
    "EXPORTS",
    "Layer",
    "READS",
    "StudioError",
    "Target",
    "UPLOAD_LIMIT",
    "export",
    "read_character",
    "read_upload",
    "safe_name",
    "serve",
]


def serve(*args, **kwargs):
    """Start the studio's web server (see `jaxik.studio._app.serve`); needs `jaxik[studio]`."""
    from ._app import serve as _serve

    return _serve(*args, **kwargs)
