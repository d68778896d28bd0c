"""Root of the backend error family, defined in the lowest layer that raises it.

``robot_link.robot_backend`` (bottom layer) must raise errors that the control loop
catches as ``policy_runtime.backend.BackendError``; since ``robot_link`` may not import
``sim_backend``, the base class lives here and ``sim_backend.types`` re-exports it
(``sim_backend.types.BackendError is robot_link.errors.BackendError``).
"""

from __future__ import annotations


class BackendError(RuntimeError):
    """A backend cannot serve a request (not connected, closed, bad command)."""
