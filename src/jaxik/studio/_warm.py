"""The studio's background compiles: at start-up the drawing, the live IK and an apply of a
hand's reach; then, once per structure the user sets (the targets' bones, the locks, the
contacts switch), an apply of exactly what is set, on a copy of the document. A structure's
first apply compiles its edit, tens of seconds on two cores: compiled while the user is still
posing, the Apply button finds it ready, or waits for the compile in flight rather than
compiling the same programs a second time beside it."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from .._cache import CompileNotice
from ._document import Document
from ._live import draw

__all__ = ["Warmer", "structure_of"]


def structure_of(doc: Document) -> tuple:
    """What an apply's compiled programs depend on, beyond the rig: the bones with targets,
    the locks of each kind and the contacts switch (not where the targets are)."""
    bones = frozenset(t.bone for t in doc.targets)
    return (doc.source, doc.animation, bones, doc.locks, doc.rot_locks, doc.keep_contacts)


class Warmer:
    """One background compile at a time over `doc`; `note` shows its progress."""

    def __init__(self, doc: Document, note: Callable[[str], None]):
        self.doc, self.note = doc, note
        self.thread: threading.Thread | None = None
        self.warmed: set = set()  # the structures compiled (or being compiled)
        self.enabled = False  # by `start_up`: a studio started without warm-up compiles on use
        self._guard = threading.Lock()

    def busy(self) -> bool:
        """Whether a background compile is running (other than the caller itself)."""
        t = self.thread
        return t is not None and t.is_alive() and t is not threading.current_thread()

    def wait(self) -> None:
        t = self.thread
        if self.busy() and t is not None:
            t.join()

    def _start(self, run, name: str) -> threading.Thread:
        thread = threading.Thread(target=run, daemon=True, name=name)
        self.thread = thread
        thread.start()
        return thread

    def start_up(self, apply: bool = True) -> threading.Thread:
        """The drawing and the live IK of a hand, then (with `apply`) an apply of a reach of
        that hand on a copy of the document, then the structure set meanwhile; from then on
        each new structure's apply (`structure`)."""
        self.enabled = apply

        def run():
            doc = self.doc
            t = time.perf_counter()
            try:
                self.note("compiling the live IK in the background...")
                draw(doc.skeleton, doc.meshes, doc.motion.frame(doc.frame))
                hand = [e for e in doc.limb_ends if "hand" in e.lower() or "wrist" in e.lower()]
                if hand:
                    # a drag of the hand on a copy of the document (the live solve), then
                    # an apply of it: the first real ones reuse their programs
                    end = hand[-1]
                    trial = Document(doc.character, doc.source, animation=doc.animation)
                    trial.set_frame(doc.num_frames // 2)
                    p = trial.display().positions[doc.skeleton.index(end)]
                    trial.set_target(p + 0.01 * doc.up.height, end)
                    trial.display()
                    if apply and doc.num_frames > 1:
                        self.note(f"live IK ready; compiling apply ({end}) in the background...")
                        with CompileNotice(f"apply ({end}) in the background", say=self.note):
                            trial.apply()
                        self.warmed.add(structure_of(trial))
                self.note(f"ready (compiled in {time.perf_counter() - t:.1f} s)")
            except Exception as e:  # the studio still works: programs compile on first use
                self.note(f"background compilation stopped: {e}")
            if apply:
                self.structure()

        return self._start(run, "jaxik-warm-up")

    def structure(self) -> threading.Thread | None:
        """Compile the apply of the targets and locks now set, once per structure; None when
        there is nothing to compile, it is compiled, or another compile runs (that one looks
        again when it ends)."""
        doc = self.doc
        with doc.locked(), self._guard:
            if not self.enabled or not doc.targets or doc.num_frames < 2 or self.busy():
                return None
            key = structure_of(doc)
            if key in self.warmed:
                return None
            self.warmed.add(key)
            trial = doc.copy()

            def run():
                t = time.perf_counter()
                try:
                    with CompileNotice("this apply in the background", say=self.note) as said:
                        trial.apply()
                    if said.shown:
                        self.note(f"ready (apply compiled in {time.perf_counter() - t:.1f} s)")
                except Exception:  # noqa: S110 - the user's own apply says what is wrong
                    pass
                self.structure()  # what the user set meanwhile

            return self._start(run, "jaxik-warm-apply")
