"""Pictures for the dashboard and the report: PNG bytes of arrays and figures, the label colours, matplotlib
off-screen."""

from __future__ import annotations

import io

import numpy as np


def png_bytes(rgba: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgba).save(buf, format="PNG", compress_level=3)
    return buf.getvalue()


def label_palette(n: int = 20) -> np.ndarray:
    import matplotlib

    cm = matplotlib.colormaps["tab20"]
    return (np.array([cm(i % 20) for i in range(n)]) * 255).astype(np.uint8)


def figure_png(fig, dpi: int = 100) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
