"""anchortools: driving logs to decision-anchored VLA planners (AnchorVLA)."""

from __future__ import annotations

__version__ = "0.1.0"

from anchortools.errors import AnchortoolsError, CompatibilityError, InputError

__all__ = ["AnchortoolsError", "CompatibilityError", "InputError", "__version__"]
