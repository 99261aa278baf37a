"""What the figures share: matplotlib without a display, and one way to save a figure."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: the commands run on machines without a display
import matplotlib.pyplot as plt  # noqa: E402

from dcjax import distributed  # noqa: E402


def save(fig, path: Path, dpi: int = 120) -> None:
    """Write ``fig`` to ``path`` (with several processes, process 0 alone) and close it."""
    if distributed.is_writer():
        fig.savefig(path, dpi=dpi)
    plt.close(fig)
