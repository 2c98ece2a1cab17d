"""``drive``: closed-loop driving of trained runs and reference drivers, scored the Bench2Drive way.

See docs/drive.md. Importing this package imports neither highway-env nor torch.
"""

from __future__ import annotations
