"""Every figure of the paper, one command: ``python -m experiments.reproduce [--quick] --out DIR``.

Runs F1 (fisheries), F2 (crosswalk Pareto frontiers), F3 (training curves), F4 (policy
slices) and F5 (success against budget) into DIR, then writes ``DIR/report.md``: every figure
and, for each claim of the paper, our number beside the paper's and whether the claim holds
here. Each experiment keeps its JSON and PNG in DIR and saves every trained network under
``DIR/checkpoints``; a rerun skips whatever is finished (a killed run loses at most the sweep in
progress) and gives the same report. Compiled programs are kept in a cache shared by every
results folder on this CPU (:func:`shared_compile_cache`; ``--compile-cache DIR`` for another
folder), so a resumed or repeated run does not compile them again.

Every trained network is its run's best in-program snapshot, scored again on new episodes, as
the paper's released code kept its best evaluated network (``--select best``, the default;
``--select final`` keeps each run's last network, as this project did before).

Presets: ``full`` (the paper's budgets), ``--quick`` (minutes, reduced budgets and seeds),
``--preset tiny`` (seconds of training, for tests only). The methods beyond the paper (the
rule-based controller's correction, the time-aware fisheries) run in the full and tiny presets;
``--no-extensions`` / ``--extensions`` overrides the preset.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import jax

from dcjax import distributed
from envs_jax import crosswalk as cw
from experiments import (
    budget,
    crosswalk_curves,
    crosswalk_pareto,
    fisheries_f1,
    policy_slices,
    report,
    report_claims,
)
from experiments.common import (
    command,
    cpu_fingerprint,
    holds_out,
    join_processes,
    non_negative_int,
    out_dir,
    positive_int,
    read_json,
    use_all_cores,
    write_json,
    write_text,
)
from experiments.training import SELECT_HELP, SELECTIONS, check_select

STAGES = ("f1", "f2", "f3", "f4", "f5")
# The methods beyond the paper (the controller correction in F2, F3 and F5; the time-aware
# fisheries in F1) per preset: the quick preset leaves them out to stay a few-minute job
# (each is several programs to compile); tiny keeps them so that the tests cover them.
EXTENSIONS = {"full": True, "quick": False, "tiny": True}
PRESETS = ("full", "quick", "tiny")


def shared_compile_cache() -> Path:
    """The default compile cache, shared by every results folder of this user on this CPU:
    ``$DCJAX_COMPILE_CACHE``, else ``$XDG_CACHE_HOME/dcjax`` (``~/.cache/dcjax``), in a folder
    named by the JAX version and the CPU (:func:`experiments.common.cpu_fingerprint`). XLA
    compiles for the CPU it runs on, so programs compiled on another CPU, or by another JAX,
    are never loaded; a cached program gives the same results as a fresh compilation."""
    root = os.environ.get("DCJAX_COMPILE_CACHE")
    if not root:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "dcjax"
    return Path(root) / f"jax-{jax.__version__}-{cpu_fingerprint()}"


def enable_compile_cache(path: Path) -> None:
    """Persist XLA programs on disk: a resumed (or repeated) run skips their compilation.

    The XLA-internal caches stay off: their folder would enter every program's cache key and
    tie the cache to its location (measured: a copied cache missed every entry)."""
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_enable_xla_caches", "none")


@holds_out
def run(
    out: Path,
    preset: str = "full",
    configs: int | None = None,
    compile_cache: Path | None | bool = True,
    select: str = "best",
    env: str = cw.DEFAULT_ENV,
    base_seed: int = 0,
    seeds: int | None = None,
    schedule_seeds: int | None = None,
    extensions: bool | None = None,
) -> Path:
    """Run (or resume) F1-F5 into ``out`` and write the report. ``compile_cache``: True for
    :func:`shared_compile_cache`, a folder, or False. ``select``: which network of every trained
    run is kept, saved and scored (``experiments.training.SELECTIONS``). ``env``: the crosswalk
    environment preset of F2-F5 (``envs_jax.crosswalk.ENVS``). ``base_seed`` shifts every
    training and evaluation seed (the sampled schedules stay); ``seeds`` overrides the seed
    counts of F1 and F5, ``schedule_seeds`` the seeds per schedule of F2. ``extensions``: also
    the methods beyond the paper (None: the preset's choice, ``EXTENSIONS``); a later run with
    them on adds them to the same folder, training nothing else."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}: one of {PRESETS}")
    extensions = EXTENSIONS[preset] if extensions is None else bool(extensions)
    check_select(select)
    cw.env_facts(env)
    out.mkdir(parents=True, exist_ok=True)
    if compile_cache:
        cache = shared_compile_cache() if compile_cache is True else Path(compile_cache)
        enable_compile_cache(cache)
    log_path = out / "reproduce.json"
    log = read_json(log_path) if log_path.exists() else {}
    settings = {
        "preset": preset,
        "configs": configs,
        "select": select,
        "env": env,
        "base_seed": base_seed,
        "seeds": seeds,
        "schedule_seeds": schedule_seeds,
    }
    if any(log.get(k) != v for k, v in settings.items()):
        log = {**settings, "stages": {}}
    jobs = {
        "f1": lambda: fisheries_f1.figure(
            out,
            seeds=seeds,
            preset_name=preset,
            select=select,
            base_seed=base_seed,
            extensions=extensions,
        ),
        "f2": lambda: crosswalk_pareto.run(
            out, preset, configs, select, env, schedule_seeds, base_seed, extensions
        ),
        "f3": lambda: crosswalk_curves.run(out),
        "f4": lambda: policy_slices.run(out),
        "f5": lambda: budget.run(out, preset, select, env, seeds, base_seed, extensions),
    }
    for stage in STAGES:
        entry = log["stages"].setdefault(stage, {"wall_time_s": 0.0, "done": False})
        # A finished stage runs again: each experiment skips what it finished, so this costs
        # seconds, and a method added since (e.g. beyond the paper) trains into the same run.
        print(f"== {stage} ==" + (" (finished before: resuming)" if entry["done"] else ""))
        t0 = time.perf_counter()
        jobs[stage]()
        # Time spent over every attempt (a resumed stage adds its own share).
        entry["wall_time_s"] += time.perf_counter() - t0
        entry["done"] = True
        write_json(log_path, log)
    write_json(out / "claims.json", {"settings": settings, "claims": report_claims.all_claims(out)})
    report_path = out / "report.md"
    write_text(report_path, report.render_report(out, log))
    return report_path


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.reproduce",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True)
    parser.add_argument("--quick", action="store_true", help="the quick preset (minutes)")
    parser.add_argument("--preset", choices=PRESETS, default=None, help="overrides --quick")
    parser.add_argument("--configs", type=positive_int, default=None, help="F2 schedules")
    parser.add_argument(
        "--seeds", type=positive_int, default=None, help="seeds of F1 and F5 (preset's default)"
    )
    parser.add_argument(
        "--schedule-seeds", type=positive_int, default=None, help="F2 seeds per schedule"
    )
    parser.add_argument(
        "--base-seed",
        type=non_negative_int,
        default=0,
        help="shifts every training and evaluation seed (the schedules stay)",
    )
    parser.add_argument("--select", choices=SELECTIONS, default="best", help=SELECT_HELP)
    parser.add_argument(
        "--compile-cache",
        type=Path,
        default=None,
        help="where compiled programs are kept (default: one cache per CPU and JAX version, "
        "shared by every results folder: $DCJAX_COMPILE_CACHE, else ~/.cache/dcjax)",
    )
    parser.add_argument(
        "--no-compile-cache", action="store_true", help="do not keep compiled programs"
    )
    parser.add_argument("--env", choices=sorted(cw.ENVS), default=cw.DEFAULT_ENV, help=cw.ENV_HELP)
    parser.add_argument(
        "--extensions",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also the methods beyond the paper (default: on for full and tiny, off for quick); "
        "--no-extensions reproduces the paper's figures only",
    )
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    preset = args.preset or ("quick" if args.quick else "full")
    t0 = time.perf_counter()
    cache = False if args.no_compile_cache else (args.compile_cache or True)
    report = run(
        args.out,
        preset,
        args.configs,
        cache,
        args.select,
        args.env,
        args.base_seed,
        args.seeds,
        args.schedule_seeds,
        args.extensions,
    )
    print(f"wrote {report} ({time.perf_counter() - t0:.0f} s in this invocation)")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
