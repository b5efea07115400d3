"""Figures of the paper, one module per stage; matplotlib with the Agg backend."""

import matplotlib

matplotlib.use("Agg")

from pathlib import Path  # noqa: E402


def save_figure(fig, out: str | Path, dpi: int = 150) -> Path:
    """Write ``fig`` as the PNG ``out`` and a PDF beside it; close it; return ``out``."""
    import matplotlib.pyplot as plt

    out = Path(out).with_suffix(".png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    fig.savefig(out.with_suffix(".pdf"))
    plt.close(fig)
    return out
