"""Saving the experiments' figures small enough to commit: Agg canvas, 256-colour PNG."""

from __future__ import annotations

import io
from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image


def save_figure(fig: Figure, path: Path, dpi: int = 100) -> Path:
    """Render ``fig`` without pyplot and write it as a palette PNG (lines and fills of a
    few colours lose nothing visible; the file is a third of the RGBA one)."""
    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    buffer.seek(0)
    with Image.open(buffer) as image:
        palette = image.convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
        palette.save(path, format="PNG", optimize=True)
    return path
