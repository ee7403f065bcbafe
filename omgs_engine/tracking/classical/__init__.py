"""Classical monocular tracking frontend (the CPU default, no learned weights): see :mod:`.frontend`."""

from .frontend import ClassicalFrontend

__all__ = ["ClassicalFrontend"]
