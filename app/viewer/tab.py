"""What a tab of the panel sees of its browser tab's session: the ``Session`` protocol.

The tab modules (``explore``, ``complete``, ``annotate``) take the session as this protocol
instead of importing ``session.py`` (which composes them), so imports run one way:
``session`` -> tabs -> ``tab`` / ``layers``. A new tab is a class built as
``Tab(session, gui)`` inside ``tabs.add_tab(...)``, with an ``on_model(name, model, info)``
hook that ``TabSession.select_model`` calls inside its suspended, atomic block.

Suspension: viser fires ``on_update`` in the thread that sets a value, so a per-thread depth
counter suppresses exactly the callbacks of our own programmatic sets, never a client's edit
that another pool thread handles at the same moment (a shared counter dropped such edits now
and then).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from shapespace.app.viewer.frames import Rigid
from shapespace.app.viewer.layers import Layers
from shapespace.core.data.grasps import Grasp

if TYPE_CHECKING:
    import viser
    from shapespace.app.service import Service

NONE = "(none)"  # the option of a dropdown with nothing to choose


class Suspension(threading.local):
    """A per-thread depth counter of programmatic updates (see the module docstring)."""

    def __init__(self) -> None:
        self.depth = 0


@contextmanager
def counting(counter: Suspension) -> Iterator[None]:
    """Count one level of suspension in this thread for the ``with`` block."""
    counter.depth += 1
    try:
        yield
    finally:
        counter.depth -= 1


class Session(Protocol):
    """The shared per-client state and services a tab uses (``TabSession`` implements it).

    State is read and written under ``lock``; ``latent (q,)``, ``frame`` (model ->
    displayed frame), ``observed (N, 3)``, ``grasps_json`` (the editor's document).
    """

    client: viser.ClientHandle
    service: Service
    lock: threading.RLock
    layers: Layers
    model_name: str | None
    model: Any
    info: dict[str, Any]
    latent: np.ndarray
    frame: Rigid
    observed: np.ndarray | None
    observed_viewpoint: np.ndarray | None
    result: dict[str, Any] | None
    shape_points: np.ndarray
    grasps_json: list[dict[str, Any]]
    grasps_version: int
    grasps_dirty: bool
    conflict_version: int | None
    warped: tuple[Grasp, ...]

    @property
    def suspended(self) -> bool:
        """True while this thread is setting controls programmatically."""
        ...

    def suspend(self) -> AbstractContextManager[None]:
        """A block whose control updates fire no callbacks (in this thread)."""
        ...

    def guard(self, fn: Callable[[], Any]) -> None:
        """Run a callback; a failure is reported in the panel, never kills the viewer."""
        ...

    def say(self, text: str, *, error: bool = False, where: Any = None) -> None:
        """Show ``text`` in the status line (and in ``where``, a markdown handle)."""
        ...

    def select_model(self, name: str) -> None:
        """Show model ``name`` (its canonical, sliders at the mean, its saved grasps)."""
        ...

    def set_latent(self, latent: Any, *, unless_changed: Any = None) -> bool:
        """Set every slider (one message burst) and recompute the scene once; not when
        ``unless_changed()`` is true (checked under the session's lock). Whether it was set."""
        ...

    def request_update(self) -> None:
        """Recompute the shape and the grasps for the newest latent (coalesced)."""
        ...

    def apply_visibility(self) -> None:
        """Show or hide every layer from the "Layers" checkboxes and the state."""
        ...

    def zoom_to_fit(self) -> None:
        """Frame everything that is shown."""
        ...

    def set_references(self, refs: dict[str, np.ndarray]) -> None:
        """The error overlay's reference clouds ``{kind: (N, 3)}`` (displayed frame)."""
        ...
