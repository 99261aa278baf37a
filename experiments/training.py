"""Shared by the training commands: run a sweep with progress and logs, save every policy."""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from dcjax import checkpoint, distributed, parallel, sweep
from dcjax.dqn import HParams, Trainer
from dcjax.evaluate import make_evaluator

# Which network of a run a command saves and scores. "best", the default of every training
# command, is what the paper's released code did: its crosswalk training script (with
# DeepCorrections.jl, on DeepQLearning.jl) ran DeepQLearning.jl's training loop with
# verbose=true, which saves the network whenever its latest evaluation (the mean undiscounted
# return of 100 greedy episodes of the training environment, every eval_freq = 10k samples)
# scores at least the best so far (checked every save_freq = 5k samples after train_start; 10k
# in another version of the script), and restores the saved network at the end. Here the
# evaluation is the command's in-program one (the evaluation configuration's episodes, every
# eval_every samples), ties going to the later network as there ("DQNConfig.keep_best").
SELECTIONS = ("final", "best")
SELECT_HELP = (
    "the network of each run kept, saved and scored: the snapshot of its best in-program "
    "evaluation, scored again on new episodes (default, as the paper's released DQN code), or "
    "its last one"
)


def run_sweep(
    trainer: Trainer,
    seeds: list[int],
    hparams: HParams,
    settings: list[dict],
    out: Path,
    name: str,
    resume_state: bool = True,
    checkpoint_every: int | None = None,
    mode: str = "map",
    num_chunks: int | None = None,
) -> sweep.SweepResult:
    """Train all runs; metrics stream to ``out/<name>_metrics.csv``; the whole training
    state is checkpointed to ``out/<name>_state.npz`` every ``checkpoint_every`` chunks, by
    default about once a minute (:func:`dcjax.sweep.run`), so an interrupted command resumes
    where it stopped.

    The state file outlives the training: the caller removes it with :func:`discard_state`
    once the sweep's results are on disk. A command killed while it scores or saves the
    trained runs then resumes from the last checkpoint, instead of training the whole sweep
    again (the scoring takes seconds to minutes: a new evaluation program, 1000 episodes per
    run for the crosswalk)."""
    path = state_path(out, name) if resume_state else None
    result = sweep.run(
        trainer,
        sweep.run_keys(seeds),
        hparams,
        settings=settings,
        csv_path=out / f"{name}_metrics.csv",
        checkpoint_path=path,
        checkpoint_every=checkpoint_every,
        # Not after the last chunk: it would only be deleted once the caller has saved the
        # policies; a resume from the last periodic save repeats about a minute of training.
        save_last=False,
        desc=name,
        mode=mode,
        num_chunks=num_chunks,
        full_state=False,  # the callers save and score the networks only
    )
    record_diverged(out, name, result, settings)
    return result


DIVERGED: list[dict] = []  # this process's diverged runs, for the command's exit status
DIVERGED_FILE = "diverged.json"


def record_diverged(out: Path, name: str, result: sweep.SweepResult, settings: list[dict]):
    """Note every run of the sweep whose parameters stopped being finite, with the chunk,
    in ``out/diverged.json`` and for the command's exit (:func:`experiments.common.command`).
    The sweep's other runs and every finished result are kept; a resume skips a finished
    sweep, diverged runs included."""
    found = [
        {"sweep": name, "run": r, "settings": settings[r], "chunk": c}
        for r, c in result.diverged().items()
    ]
    if not found:
        return
    DIVERGED.extend(found)
    path = out / DIVERGED_FILE
    known = json.loads(path.read_text()) if path.exists() else []
    seen = {(d["sweep"], d["run"]) for d in known}
    known += [d for d in found if (d["sweep"], d["run"]) not in seen]
    with checkpoint.atomic_file(path, "w") as f:
        json.dump(known, f, indent=2, default=str)


def state_path(out: Path, name: str) -> Path:
    """Where :func:`run_sweep` checkpoints the training state of sweep ``name``."""
    return out / f"{name}_state.npz"


def discard_state(out: Path, name: str) -> None:
    """Remove sweep ``name``'s training state (:func:`run_sweep`), once its results are
    written: the saved policies are much smaller (a crosswalk DQN run's state holds a 286 MB
    replay buffer)."""
    if distributed.is_writer():
        state_path(out, name).unlink(missing_ok=True)


def save_policies(
    result: sweep.SweepResult,
    trainer: Trainer,
    settings: list[dict],
    out: Path,
    name: str,
    network: dict,
    extra: dict | list[dict] | None = None,
    tags: list[str] | None = None,
    flat_params: np.ndarray | None = None,
) -> list[str]:
    """One checkpoint per run: the Q-network's parameters with everything needed to rebuild
    and evaluate it (network architecture, learner config, hyperparameters, seed, metrics).

    Files are ``out/checkpoints/<name>_<tag>.npz``; the tag defaults to the run's settings.
    ``extra``: more config entries, the same for every run or one dict per run.
    ``flat_params``: the flat parameters to save (runs, P), if not the final ones (e.g. each
    run's best snapshot)."""
    paths = []
    flat = np.asarray(result.state.params if flat_params is None else flat_params)
    for i, run_settings in enumerate(settings):
        params = trainer.unravel(jax.numpy.asarray(flat[i]))
        tag = (
            tags[i]
            if tags is not None
            else "_".join(
                f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in run_settings.items()
            )
        )
        path = out / "checkpoints" / f"{name}_{tag}.npz"
        config = {
            "name": name,
            "network": network,
            "dqn": dataclasses.asdict(trainer.config),
            "run": run_settings,
            "final_metrics": {k: float(v[i, -1]) for k, v in result.metrics.items()},
            **((extra[i] if isinstance(extra, list) else extra) or {}),
        }
        json.dumps(config)  # fail early on anything that is not plain data
        checkpoint.save(path, params, config)
        paths.append(str(path))
    return paths


# A sweep result -> each run's kept network as flat parameters (runs, P) or None for the
# last ones, where each was taken (None likewise), and each run's score: a command's
# ``chosen_metrics`` (crosswalk) or ``chosen_scores`` (fisheries) bound to its evaluation.
Scorer = Callable[[sweep.SweepResult], tuple[np.ndarray | None, list | None, Any]]


@dataclasses.dataclass(frozen=True)
class Trained:
    """A sweep whose chosen networks are scored and saved (:func:`train_and_save`)."""

    result: sweep.SweepResult
    flat: np.ndarray | None  # the kept networks (runs, P); None: the last ones
    selected: list[dict] | None  # where each kept snapshot was taken; None: the last ones
    scores: Any  # the scorer's, per run
    checkpoints: list[str]  # each run's saved network
    wall_time_s: float = 0.0  # the training's


def pick_and_save(
    result: sweep.SweepResult,
    trainer: Trainer,
    settings: list[dict],
    out: Path,
    name: str,
    network: dict,
    score: Scorer,
    extra: dict | list[dict] | None = None,
    tags: list[str] | None = None,
    wall_time_s: float = 0.0,
) -> Trained:
    """Each run's network chosen and scored by ``score``, saved (:func:`save_policies`) with
    where it was taken in its config."""
    flat, selected, scores = score(result)
    extra = with_selected(extra, selected, len(settings))
    paths = save_policies(result, trainer, settings, out, name, network, extra, tags, flat)
    return Trained(result, flat, selected, scores, paths, wall_time_s)


def train_and_save(
    trainer: Trainer,
    seeds: list[int],
    hparams: HParams,
    settings: list[dict],
    out: Path,
    name: str,
    network: dict,
    score: Scorer,
    extra: dict | list[dict] | None = None,
    tags: list[str] | None = None,
    **options,
) -> Trained:
    """Train the sweep (:func:`run_sweep`, with its ``options``), then :func:`pick_and_save`.

    The sweep's state file stays: the caller removes it (:func:`discard_state`) once it has
    recorded the results, so that a command killed before then resumes without retraining."""
    t0 = time.perf_counter()
    result = run_sweep(trainer, seeds, hparams, settings, out, name, **options)
    wall = time.perf_counter() - t0
    return pick_and_save(result, trainer, settings, out, name, network, score, extra, tags, wall)


def best_snapshots(result: sweep.SweepResult) -> tuple[np.ndarray, list[dict]]:
    """Each run's best snapshot (``DQNConfig.keep_best``): the flat parameters (runs, P) and
    where it was taken (chunk index, samples, in-program score)."""
    best = result.state.best
    if best is None:
        raise ValueError("the runs kept no best snapshot: train with DQNConfig.keep_best")
    selected = []
    for i, at in enumerate(np.asarray(best.samples).tolist()):
        chunks = np.flatnonzero(result.metrics["samples"][i] == at)
        if at < 0 or len(chunks) != 1:
            raise RuntimeError(f"run {i} has no evaluation with a finite score to select")
        selected.append(
            {"chunk": int(chunks[0]), "samples": int(at), "score": float(best.score[i])}
        )
    return np.asarray(best.params), selected


def check_select(select: str) -> None:
    """A ValueError unless ``select`` is one of ``SELECTIONS`` (before anything compiles)."""
    if select not in SELECTIONS:
        raise ValueError(f"invalid select={select!r}: one of {SELECTIONS}")


def chosen(result: sweep.SweepResult, select: str) -> tuple[np.ndarray | None, list | None]:
    """The networks ``select`` picks (``SELECTIONS``): ``(None, None)`` for the last ones (the
    final parameters), else :func:`best_snapshots`."""
    check_select(select)
    return (None, None) if select == "final" else best_snapshots(result)


def run_hypers(hparams: HParams | None, runs: int) -> list | None:
    """Each run's ``HParams.q`` of stacked HParams (a correction's frozen network and weights),
    or None where the Q-model takes none."""
    if hparams is None or hparams.q is None:
        return None
    return [jax.tree.map(lambda x, i=i: x[i], hparams.q) for i in range(runs)]


@functools.lru_cache(maxsize=8)
def greedy_evaluator(trainer: Trainer, make_env, params, episodes: int, max_steps: int):
    """``run(key, (flat, hyper)) -> EvalResult``: the greedy policy of ``trainer``'s Q-model
    (flat parameters, its ``HParams.q``) on ``episodes`` episodes of ``make_env()`` with
    ``params``. Built once per set of arguments, so that the runs of one trainer scored in
    turns share one compiled evaluation (F1's four corrections, F5's budgets of a method)."""
    act = lambda key, obs, theta: trainer.greedy(theta[0], obs, theta[1])
    return make_evaluator(make_env(), params, act, episodes, max_steps)


def rescore_rows(
    trainer: Trainer,
    make_env,
    params,
    episodes: int,
    max_steps: int,
    flat: np.ndarray,
    hypers: list | None = None,
    seed: int = 0,
) -> list:
    """The ``EvalResult`` of each row of ``flat`` (runs, P), greedy, on the same ``episodes``
    episodes from ``jax.random.key(seed)`` (:func:`greedy_evaluator`). ``hypers``: each run's
    ``HParams.q`` (a correction's frozen network and weights), if any."""
    run = greedy_evaluator(trainer, make_env, params, episodes, max_steps)
    hypers = hypers or [None] * len(flat)
    key = jax.random.key(seed)
    # Each row its own call of the one program, the rows executed concurrently (the same
    # results as one after the other: parallel.concurrently).
    score = lambda row, hyper: run(key, (jax.numpy.asarray(row), hyper))
    return parallel.concurrently(score, list(flat), hypers, compiled=False)


def with_selected(extra: dict | list[dict] | None, selected: list | None, runs: int):
    """``save_policies``' ``extra`` with each run's ``selected`` snapshot record added."""
    if selected is None:
        return extra
    base = extra if isinstance(extra, list) else [extra or {}] * runs
    return [{**e, "selected": s} for e, s in zip(base, selected, strict=True)]
