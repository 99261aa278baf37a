"""What a sweep reports after each chunk (:class:`ChunkLog`): the metrics CSV, TensorBoard
scalars, the progress bar, and a warning for runs that diverged."""

from __future__ import annotations

import csv
import io
import warnings
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dcjax import checkpoint


class ChunkLog:
    """The metrics of a sweep's chunks so far (``history``: name -> one (runs,) array per
    chunk) and their reports, made by :meth:`record` after every chunk.

    ``csv_path``: rewritten whole (atomically) after each chunk, one row per run and chunk with
    the run's ``settings``; TensorBoard scalars go beside it (``<csv_path without suffix>/``)
    when tensorboardX is installed. ``start``/``history``: where a resumed sweep stands.
    """

    def __init__(
        self,
        settings: list[dict],
        total: int,
        *,
        csv_path: Path | None = None,
        progress: bool = True,
        desc: str = "training",
        start: int = 0,
        history: dict[str, list] | None = None,
    ):
        self.settings = settings
        self.csv_path = None if csv_path is None else Path(csv_path)
        self.history: dict[str, list] = history or {}
        self.progress = progress
        self._bar = tqdm(total=total, initial=start, desc=desc, unit="chunk", disable=not progress)
        self._writer = _tensorboard(self.csv_path.with_suffix("") if self.csv_path else None)
        self._warned: set[int] = set()

    def record(self, metrics: dict[str, np.ndarray], chunk: int) -> None:
        """Add chunk ``chunk``'s (1-based) metrics and report them."""
        for k, v in metrics.items():
            self.history.setdefault(k, []).append(v)
        last = {k: float(np.mean(v[-1])) for k, v in self.history.items()}
        self._warn_diverged(chunk)
        if self.progress:
            self._bar.update(1)
            shown = {k: last[k] for k in ("eval_score", "loss") if k in last}
            self._bar.set_postfix({k: f"{v:.3g}" for k, v in shown.items()})
        if self.csv_path is not None:
            write_csv(self.csv_path, self.stacked(), self.settings)
        if self._writer is not None:
            step = int(last["samples"])
            for k in metrics:
                self._writer.add_scalar(k, last[k], step)

    def stacked(self) -> dict[str, np.ndarray]:
        """The history as arrays (runs, chunks)."""
        return {k: np.stack(v, axis=1) for k, v in self.history.items()}

    def as_lists(self) -> dict[str, list]:
        """The history as nested lists (a checkpoint's record)."""
        return {k: [v.tolist() for v in vs] for k, vs in self.history.items()}

    def close(self) -> None:
        self._bar.close()
        if self._writer is not None:
            self._writer.close()

    def _warn_diverged(self, chunk: int) -> None:
        """Warn once per run whose parameters stopped being finite (``params_finite`` = 0)."""
        if "params_finite" not in self.history:
            return
        finite = self.history["params_finite"][-1]
        bad = [int(r) for r in np.flatnonzero(finite == 0) if r not in self._warned]
        if bad:
            self._warned.update(bad)
            warnings.warn(
                f"run(s) {bad} have non-finite parameters after chunk {chunk}: training "
                "diverged (a smaller learning rate?)",
                RuntimeWarning,
                stacklevel=4,  # record <- run <- its caller
            )


def write_csv(path: Path, metrics: dict[str, np.ndarray], settings: list[dict]) -> None:
    """One row per run and chunk: the run, its settings, the chunk, every metric."""
    names = sorted(metrics)
    runs, chunks = metrics[names[0]].shape
    setting_names = sorted({k for s in settings for k in s})
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["run", *setting_names, "chunk", *names])
    for r in range(runs):
        for c in range(chunks):
            writer.writerow(
                [
                    r,
                    *(settings[r].get(k, "") for k in setting_names),
                    c,
                    *(f"{float(metrics[n][r, c]):.6g}" for n in names),
                ]
            )
    with checkpoint.atomic_file(path, "w") as f:
        f.write(buf.getvalue())


def _tensorboard(log_dir: Path | None):
    if log_dir is None:
        return None
    try:  # optional: only when the user has tensorboardX installed
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(log_dir))
