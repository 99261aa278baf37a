"""Many training runs at once: over seeds and hyperparameters, across devices.

Every run gets its own key (so its own initialisation, exploration and environment noise) and
its own :class:`~dcjax.dqn.HParams` (learning rate, exploration schedule, the Q-model's own
hyperparameters): anything that changes no shape. :func:`grid` and :func:`stack` build the
runs; :func:`run` drives the chunks of the training scan from Python, with the reports of
:class:`dcjax.run_log.ChunkLog` after each chunk and checkpoints from which an interrupted
sweep resumes to the same result as an uninterrupted one (:mod:`dcjax.resume` checks that a
resume has the same settings). :func:`train` is the whole of every run as one jitted program.
How the runs execute, on one device or over several: :mod:`dcjax.parallel`; over several
processes: :mod:`dcjax.distributed`.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dcjax import checkpoint, distributed, parallel, resume
from dcjax.dqn import HParams, Trainer
from dcjax.run_log import ChunkLog


def _leaf(value) -> jax.Array:
    """float32, except arrays of an integer dtype (e.g. an index in ``HParams.q``), kept."""
    if isinstance(value, jax.Array | np.ndarray) and np.issubdtype(value.dtype, np.integer):
        return jnp.asarray(value)
    return jnp.asarray(value, jnp.float32)


def stack(runs: list[HParams]) -> HParams:
    """One HParams with a leading runs axis from a list (all with the same structure)."""
    if not runs:
        raise ValueError("need at least one HParams")
    for hp in runs:
        hp.check()
    return jax.tree.map(lambda *x: jnp.stack([_leaf(v) for v in x]), *runs)


def grid(base: HParams, seeds: int, **axes: list) -> tuple[list[int], HParams, list[dict]]:
    """The cartesian product of ``axes`` (HParams fields) times ``seeds`` seeds.

    Returns (seed per run, stacked HParams, the settings of each run).
    """
    if not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"invalid seeds={seeds!r}: needs an int >= 1")
    names = list(axes)
    for name in names:
        if name not in {f.name for f in dataclasses.fields(HParams)}:
            raise ValueError(f"unknown hyperparameter {name!r}")
    runs, seeds_out, settings = [], [], []
    for values in itertools.product(*(axes[n] for n in names)):
        for seed in range(seeds):
            runs.append(base.replace(**dict(zip(names, values, strict=True))))
            seeds_out.append(seed)
            settings.append({**dict(zip(names, values, strict=True)), "seed": seed})
    return seeds_out, stack(runs), settings


def run_keys(seeds: list[int], base_seed: int = 0) -> jax.Array:
    """One independent key per run: ``fold_in(key(base_seed), seed)``.

    A run's key depends only on its own seed, so a run gives the same result alone or inside
    any sweep.
    """
    if len(seeds) == 0:
        raise ValueError("need at least one seed")
    root = jax.random.key(base_seed)
    return jnp.stack([jax.random.fold_in(root, s) for s in seeds])


@dataclasses.dataclass
class SweepResult:
    state: Any  # the final TrainState of every run (leading runs axis)
    metrics: dict[str, np.ndarray]  # each (runs, chunks)
    wall_time_s: float
    resumed_from_chunk: int = 0

    def final(self, name: str) -> np.ndarray:
        return self.metrics[name][:, -1]

    def diverged(self) -> dict[int, int]:
        """run -> the first chunk (1-based) after which its parameters were not finite."""
        finite = self.metrics.get("params_finite")
        if finite is None:
            return {}
        bad = np.asarray(finite) == 0
        return {int(r): int(np.argmax(bad[r])) + 1 for r in np.flatnonzero(bad.any(axis=1))}

    def select(self, runs: list[int]) -> SweepResult:
        """The result of some runs only (in that order), e.g. one method of a joint sweep."""
        idx = np.asarray(runs, dtype=np.int64)
        return dataclasses.replace(
            self,
            state=jax.tree.map(lambda x: x[idx], self.state),
            metrics={k: v[idx] for k, v in self.metrics.items()},
        )


def train(
    trainer: Trainer, keys: jax.Array, hparams: HParams, mode: str = "map"
) -> tuple[Any, dict]:
    """The whole sweep, each run one jitted program (no progress, no checkpoints)."""
    ex = parallel.Executor(trainer, parallel.count_runs(keys, hparams), mode)
    keys, hparams = ex.spread(keys), ex.spread(hparams)
    ex.check_memory(keys, hparams)
    state, metrics = ex.train(keys, hparams)
    return state, {k: np.asarray(v) for k, v in metrics.items()}


def policy_state(state):
    """A TrainState with only what the runs' networks need: the parameters, the best
    snapshot and the counters (no replay buffer, optimiser or target network, environments)."""
    return state.replace(target_params=None, opt_state=None, buffer=None, env_state=None, obs=None)


_now = time.perf_counter  # the clock of the checkpoint schedule (a seam for its test)


def run(
    trainer: Trainer,
    keys: jax.Array,
    hparams: HParams,
    *,
    settings: list[dict] | None = None,
    csv_path: Path | None = None,
    checkpoint_path: Path | None = None,
    checkpoint_every: int | None = None,
    checkpoint_seconds: float = 60.0,
    save_last: bool = True,
    stop_after: int | None = None,
    progress: bool = True,
    desc: str = "training",
    mode: str = "map",
    num_chunks: int | None = None,
    full_state: bool = True,
) -> SweepResult:
    """Train every run chunk by chunk; resume from ``checkpoint_path`` if it exists.

    ``num_chunks``: the run length in chunks, if not the config's (with
    ``HParams.schedule_samples`` set to match, runs of several budgets share one program).
    ``stop_after``: return after this many chunks in total (for tests of interruption).
    Results are bit-identical to :func:`train` and to an uninterrupted run.

    The whole training state (replay buffers included: 286 MB per crosswalk DQN run) is saved
    to ``checkpoint_path`` after the last chunk and, on the way, after every
    ``checkpoint_every`` chunks, or by default (None) after the first chunk that ends at least
    ``checkpoint_seconds`` after the previous save, and at least nine times the previous
    save's own duration, so that saving takes at most about a tenth of the time (ten
    crosswalk DQN runs took 5-8 s to save, about as long as a chunk of their training).
    Where it is saved changes no result. ``save_last=False`` skips the save after the last
    chunk, for a caller that keeps the result itself and would only delete the file.
    ``full_state=False``: the result's state holds the policy only (:func:`policy_state`),
    for a caller that only saves and scores the networks: fetching every run's replay buffer
    to the host costs seconds (docs/performance.md).
    """
    num_runs = parallel.count_runs(keys, hparams)
    settings = settings or [{} for _ in range(num_runs)]
    if len(settings) != num_runs:
        raise ValueError(f"{len(settings)} settings for {num_runs} runs")
    hparams.check()
    if checkpoint_every is not None and (
        not isinstance(checkpoint_every, int)
        or isinstance(checkpoint_every, bool)
        or checkpoint_every < 1
    ):
        raise ValueError(
            f"invalid checkpoint_every={checkpoint_every!r}: needs an int >= 1 or None"
        )
    if (
        not isinstance(checkpoint_seconds, int | float)
        or isinstance(checkpoint_seconds, bool)
        or not checkpoint_seconds >= 0  # NaN fails too
    ):
        raise ValueError(f"invalid checkpoint_seconds={checkpoint_seconds!r}: needs a number >= 0")
    if stop_after is not None and (not isinstance(stop_after, int) or stop_after < 0):
        raise ValueError(f"invalid stop_after={stop_after!r}: needs an int >= 0 or None")
    total = trainer.config.num_chunks if num_chunks is None else num_chunks
    if not isinstance(total, int) or total < 1:
        raise ValueError(f"invalid num_chunks={num_chunks!r}: needs an int >= 1")
    record = resume.resume_record(trainer, keys, hparams, settings, total)
    # The chunk program donates the state: XLA updates the replay buffers in place.
    ex = parallel.Executor(trainer, num_runs, mode)
    keys, hparams = ex.spread(keys), ex.spread(hparams)
    template = ex.check_memory(keys, hparams)
    t0 = time.perf_counter()

    history: dict[str, list] = {}
    start = 0
    if checkpoint_path is not None and Path(checkpoint_path).exists():
        # Checkpoints hold the real runs only, so a sweep resumes on any number of devices.
        try:
            # A state may hold infinities by design (a best score of -inf before any
            # evaluation); divergence is the learner's params_finite metric.
            state, meta = checkpoint.restore(checkpoint_path, template, allow_nonfinite=True)
        except ValueError as err:
            raise ValueError(
                f"{err}. It is the state of an interrupted run with other settings (another "
                "learner configuration, network or number of runs): delete it to start again, "
                "or resume with the settings it was saved with"
            ) from err
        resume.check_resume(meta.get("resume"), record, checkpoint_path)
        start = int(meta["chunk"])
        if start > total:
            raise ValueError(
                f"{checkpoint_path} holds {start} chunks, more than this run's {total}: it is "
                "another experiment's state; delete it to start again"
            )
        history = {k: [np.asarray(c) for c in v] for k, v in meta["metrics"].items()}
        state = ex.spread(state)
    else:
        state = ex.init(keys, hparams)
    resumed = start
    writer = distributed.is_writer()  # with several processes, process 0 writes the files
    log = ChunkLog(
        settings, total, csv_path=csv_path if writer else None, progress=progress and writer,
        desc=desc, start=start, history=history,
    )  # fmt: skip
    end = total if stop_after is None else min(total, stop_after)
    last_save, save_s = _now(), 0.0
    for c in range(start, end):
        state, metrics = ex.chunk(state, hparams)
        log.record(metrics, c + 1)
        periodic = (
            (c + 1) % checkpoint_every == 0
            if checkpoint_every is not None
            else _now() - last_save >= max(checkpoint_seconds, 9 * save_s)
        )
        due = (c + 1 == end or periodic) and (save_last or c + 1 < total)
        if checkpoint_path is not None and due:
            t_save = _now()
            meta = {"chunk": c + 1, "metrics": log.as_lists(), "resume": record}
            # on every process (a collective); only process 0 writes, and nobody waits for it
            checkpoint.save(checkpoint_path, ex.gather(state), meta, sync=False)
            last_save = _now()
            save_s = last_save - t_save
    log.close()
    stacked = log.stacked()
    return SweepResult(
        state=ex.gather(state, part=None if full_state else policy_state),
        metrics=stacked,
        wall_time_s=time.perf_counter() - t0,
        resumed_from_chunk=resumed,
    )
