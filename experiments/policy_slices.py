"""Figure F4: slices of the learned crosswalk policies (``python -m experiments.policy_slices
--out DIR``).

For each policy of F2 (DQN, max-sum, max-min, and both corrections; the fastest safe one of
each method, as in F3) a map of its greedy action: x axis the ego position along the road,
y axis the position of one static pedestrian (speed 0) on the crosswalk at x_p = 25, every
other slot absent, ego speed 6 m/s. The 4-step input is the history of that constant-speed
drive (the car 3 m further back at each earlier decision step), each frame observed without
sensor noise, so the pedestrian reads as absent wherever the obstacle hides it. Writes
``DIR/slices.json`` (the action grids) and ``DIR/slices.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.colors import ListedColormap
from matplotlib.patches import Patch

from dcjax import distributed
from envs_jax import crosswalk as cw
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
from experiments.crosswalk_problem import HISTORY
from experiments.frontier import representative
from experiments.plotting import plt, save

METHODS = ("dqn", "maxsum", "maxmin", "maxsum_correction", "maxmin_correction")
EGO_SPEED = 6.0
PED_X = 25.0
EGO_X = np.linspace(0.0, 37.0, 75)  # start of the road to the goal
PED_Y = np.linspace(-10.0, 10.0, 81)  # across the crosswalk


def slice_history(ego_x, ped_y, params: cw.CrosswalkParams, k: int = HISTORY) -> jax.Array:
    """The (k, 2 + 2n) input at one grid point: oldest frame first."""
    n = params.max_peds
    back = EGO_SPEED * params.decision_period * jnp.arange(k - 1, -1, -1, dtype=jnp.float32)

    def frame(x):
        seen = ~cw.occluded(cw.ego_front(x, params), 0.0, PED_X, ped_y, params.obstacle)
        y = jnp.full((n,), cw.ABSENT_Y).at[0].set(jnp.where(seen, ped_y, cw.ABSENT_Y))
        v = jnp.full((n,), cw.ABSENT_V)
        return cw.normalise(x, jnp.float32(EGO_SPEED), y, v, params)

    return jax.vmap(frame)(ego_x - back)


def action_map(q, params: cw.CrosswalkParams) -> np.ndarray:
    """(len(PED_Y), len(EGO_X)) greedy action indices."""
    xs, ys = np.meshgrid(EGO_X, PED_Y)
    histories = jax.vmap(lambda x, y: slice_history(x, y, params))(
        jnp.asarray(xs.ravel(), jnp.float32), jnp.asarray(ys.ravel(), jnp.float32)
    )
    actions = jnp.argmax(jax.vmap(q)(histories), axis=-1)
    return np.asarray(actions).reshape(xs.shape)


@holds_out
def run(out: Path) -> dict:
    path = out / "pareto.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: run experiments.crosswalk_pareto first")
    pareto = read_json(path)
    params = cw.evaluation()
    maps = {}
    for method in METHODS:
        if method not in pareto["methods"]:
            raise ValueError(
                f"{path} has no {method} runs yet: finish experiments.crosswalk_pareto"
            )
        best, safe = representative(pareto["methods"][method]["runs"])
        fuse = cm.FUSIONS.get(method)
        policy = cm.load_q(out / best["checkpoint"], fuse=fuse)
        grid = action_map(policy.q, params)
        maps[method] = {
            "config": best["config"],
            "safe": safe,
            "checkpoint": best["checkpoint"],
            "actions": grid.tolist(),
            "action_share": {
                f"{a:g}": float(np.mean(grid == i)) for i, a in enumerate(params.accelerations)
            },
        }
    payload = {
        "methods": maps,
        "ego_x": EGO_X.tolist(),
        "ped_y": PED_Y.tolist(),
        "settings": {
            "ego_speed": EGO_SPEED,
            "ped_x": PED_X,
            "history": HISTORY,
            "accelerations": list(params.accelerations),
        },
    }
    write_json(out / "slices.json", payload)
    plot(payload, out / "slices.png")
    return payload


ACTION_COLOURS = ["#c0392b", "#f0a04b", "#d8d8d8", "#3b9b5a"]  # -4, -2, 0, +2 m/s^2


def plot(payload: dict, path: Path) -> None:
    maps = payload["methods"]
    fig, axes = plt.subplots(1, len(maps), figsize=(3.2 * len(maps), 3.6), sharey=True)
    extent = [payload["ego_x"][0], payload["ego_x"][-1], payload["ped_y"][0], payload["ped_y"][-1]]
    cmap = ListedColormap(ACTION_COLOURS)
    params = cw.evaluation()
    for ax, (method, m) in zip(np.atleast_1d(axes), maps.items(), strict=True):
        ax.imshow(
            np.asarray(m["actions"]),
            origin="lower",
            extent=extent,
            aspect="auto",
            cmap=cmap,
            vmin=-0.5,
            vmax=3.5,
            interpolation="nearest",
        )
        # Where the car's front reaches the crosswalk, and the lane the car occupies.
        ax.axvline(PED_X - 0.5 * params.ego_length, color="black", lw=0.8, ls="--")
        ax.axhspan(-0.5 * params.ego_width, 0.5 * params.ego_width, color="black", alpha=0.08)
        ax.set_title(cm.LABELS[method] + ("" if m["safe"] else "\n(no safe policy)"), fontsize=9)
        ax.set_xlabel("ego position x (m)")
    np.atleast_1d(axes)[0].set_ylabel("pedestrian position y (m)")
    handles = [
        Patch(color=c, label=f"{a:+g} m/s²")
        for c, a in zip(ACTION_COLOURS, payload["settings"]["accelerations"], strict=True)
    ]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8)
    fig.suptitle(
        f"Greedy action, ego speed {EGO_SPEED:g} m/s, one static pedestrian at x = {PED_X:g} m",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    save(fig, path, dpi=120)


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.policy_slices",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=out_dir, required=True, help="the folder of pareto.json")
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        run(args.out)
    except (FileNotFoundError, ValueError) as err:
        parser.error(str(err))
    print(f"wrote {args.out / 'slices.json'} and {args.out / 'slices.png'}")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
