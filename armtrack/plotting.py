"""matplotlib for files only: the Agg backend, PNGs written atomically with stable bytes.

Every figure armtrack draws goes through here, so no command needs a display and a figure file
is either complete or absent. matplotlib is imported on first use, never at import time.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from armtrack.fileio import atomic_write

__all__ = ["png_bytes", "pyplot", "save_png"]


def pyplot() -> Any:
    """``matplotlib.pyplot`` on the file-only Agg backend (unless a backend is already in use)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def png_bytes(fig: Any, *, dpi: int = 90, tight: bool = True) -> bytes:
    """``fig`` as PNG bytes (no software tag, so equal figures give equal bytes); closes it."""
    buf = io.BytesIO()
    fig.savefig(
        buf,
        format="png",
        dpi=dpi,
        bbox_inches="tight" if tight else None,
        metadata={"Software": None},
    )
    pyplot().close(fig)
    return buf.getvalue()


def save_png(fig: Any, path: str | Path, *, dpi: int = 90, tight: bool = True) -> Path:
    """Write ``fig`` to ``path`` as PNG, atomically, and close it; returns ``path``."""
    data = png_bytes(fig, dpi=dpi, tight=tight)
    with atomic_write(path, "wb") as f:
        f.write(data)
    return Path(path)
