"""Off-screen matplotlib and atomic PNG writes shared by the report figures."""
from __future__ import annotations

import io

from ..runtime.checkpoint import atomic_write_bytes


def pyplot():
    """matplotlib.pyplot on the Agg backend (no screen needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path, dpi: int = 130) -> None:
    """Write ``fig`` as PNG atomically (a reader never sees a half-written file) and close it."""
    plt = pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


__all__ = ["pyplot", "save_figure"]
