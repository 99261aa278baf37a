"""Figure F3: collision / success / time-out rates during training of the fastest safe policy
of each method (``python -m experiments.crosswalk_curves --out DIR``).

Nothing is retrained: every run of F2 evaluated a frozen snapshot every ``eval_every`` samples
(1000 episodes of the evaluation configuration) inside its training program, and
``DIR/pareto.json`` holds those histories. This picks, per method (DQN and the two
corrections), its fastest safe policy (no collision and >= 99% success, F2's criterion; the
one with the fewest collisions if none is safe) and plots its history; ``curves.json`` names
the run (schedule and seed). "Near-zero collisions" is collisions <= 1% *and* success >= 95%
from then on (:func:`settles_at`), so that a policy that waits until the time-out does not
count. Every run's settling point is kept too (``settles_per_run``), for the report's
comparison over all runs. Writes ``DIR/curves.json`` and ``DIR/curves.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dcjax import distributed
from experiments import crosswalk_methods as cm
from experiments.common import (
    command,
    holds_out,
    join_processes,
    out_dir,
    read_json,
    use_all_cores,
    write_json,
)
from experiments.frontier import representative
from experiments.plotting import plt, save

METHODS = ("dqn", "maxsum_correction", "maxmin_correction")
# Beyond the paper, shown when F2 has it. Its curve counts the correction's samples; its
# policy evaluation's (``evaluation_samples`` in its runs) came before.
EXTENSIONS = ("controller_correction",)
NEAR_ZERO = 0.01  # "near 0% collisions": at most 1% of the evaluation episodes
CROSSES = 0.95  # ... while at least 95% of them succeed


def settles_at(
    samples: list[int],
    crash: list[float],
    success: list[float],
    level: float = NEAR_ZERO,
    crosses: float = CROSSES,
) -> int | None:
    """The first evaluation from which collisions stay <= ``level`` and successes >=
    ``crosses``; None if there is none."""
    ok = [c <= level and s >= crosses for c, s in zip(crash, success, strict=True)]
    for i in range(len(ok)):
        if all(ok[i:]):
            return samples[i]
    return None


@holds_out
def run(out: Path) -> dict:
    path = out / "pareto.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: run experiments.crosswalk_pareto first")
    pareto = read_json(path)
    curves = {}
    extensions = [m for m in EXTENSIONS if m in pareto["methods"]]
    for method in (*METHODS, *extensions):
        if method not in pareto["methods"]:
            raise ValueError(
                f"{path} has no {method} runs yet: finish experiments.crosswalk_pareto"
            )
        best, safe = representative(pareto["methods"][method]["runs"])
        curve = best["curve"]
        runs = pareto["methods"][method]["runs"]
        curves[method] = {
            "config": best["config"],
            "schedule_seed": best.get("schedule_seed", 0),
            "seed": best["seed"],
            "safe": safe,
            "exploration_fraction": best["exploration_fraction"],
            "eps_end": best["eps_end"],
            # Of the network its run kept (pareto.json's): the last one only with --select final.
            "time_to_cross": best["time_to_cross"],
            **curve,
            "settles_below_1pct_at": settles_at(curve["samples"], curve["crash"], curve["success"]),
            "settles_per_run": [
                settles_at(r["curve"]["samples"], r["curve"]["crash"], r["curve"]["success"])
                for r in runs
            ],
            "samples_per_run": pareto["methods"][method]["samples_per_run"],
            "evaluation_samples": best.get("evaluation_samples", 0),
        }
    payload = {
        "methods": curves,
        "near_zero_level": NEAR_ZERO,
        "success_level": CROSSES,
        "paper": "corrections near 0% collisions within about 100k samples; DQN needs 300k+",
        "settings": {"source": "pareto.json in-training evaluations", **pareto["settings"]},
    }
    write_json(out / "curves.json", payload)
    plot(payload, out / "curves.png")
    return payload


COLOURS = {
    "dqn": "#7a7a7a",
    "maxsum_correction": "#2f6db3",
    "maxmin_correction": "#d9822b",
    "controller_correction": "#c2185b",
}


def plot(payload: dict, path: Path) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharex=True)
    titles = {
        "crash": "collision rate (%)",
        "success": "success rate (%)",
        "timeout": "time-outs (%)",
    }
    for ax, outcome in zip(axes, ("crash", "success", "timeout"), strict=True):
        for method, c in payload["methods"].items():
            run = f"schedule {c['config']}, seed {c['seed']}"
            label = f"{cm.LABELS[method]} ({run}" + (")" if c["safe"] else ", no safe policy)")
            if c.get("evaluation_samples"):
                label += f", after {c['evaluation_samples'] // 1000}k of policy evaluation"
            ax.plot(
                [s / 1000 for s in c["samples"]],
                [100 * v for v in c[outcome]],
                color=COLOURS[method],
                lw=1.6,
                label=label,
            )
        ax.set_title(titles[outcome], fontsize=10)
        ax.set_xlabel("training samples (thousands)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    episodes = payload["settings"]["preset"]["episodes"]
    fig.suptitle(
        f"Crosswalk: the fastest safe policy of each method during training (safe: no "
        f"collision, >= 99% success; frozen snapshots, {episodes} evaluation episodes)",
        fontsize=10,
    )
    fig.tight_layout()
    save(fig, path, dpi=120)


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.crosswalk_curves",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True, help="the folder of pareto.json")
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        payload = run(args.out)
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    for method, c in payload["methods"].items():
        print(
            f"{cm.LABELS[method]:<22} config {c['config']}: collisions stay <= 1% from "
            f"{c['settles_below_1pct_at']} samples"
        )
    print(f"wrote {args.out / 'curves.json'} and {args.out / 'curves.png'}")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
