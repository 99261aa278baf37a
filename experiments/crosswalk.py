"""Occluded crosswalk experiments.

``python -m experiments.crosswalk baselines --episodes 2000 --out DIR``: the constant-acceleration
policies and the rule-based controller in the training and evaluation configurations; writes
``DIR/baselines.json`` with collision / success / time-out rates (fractions) and the mean time
to cross (seconds, over successful episodes).

``python -m experiments.crosswalk render --policy rule_based --out DIR``: one episode of a
policy as a strip of frames (PNG) and an animated GIF.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
from tqdm import tqdm

from dcjax.evaluate import EvalResult, fixed_policy, make_evaluator, record_episode
from envs_jax import crosswalk as cw
from envs_jax import render
from experiments.common import machine, positive_int, write_json

CONFIGS = {"train": cw.train, "eval": cw.evaluation}


def policy_names(params: cw.CrosswalkParams) -> list[str]:
    return [f"accel_{a:g}" for a in params.accelerations] + ["rule_based"]


def make_policy(name: str, params: cw.CrosswalkParams):
    """A policy ``(key, obs, theta) -> action index`` by name: ``accel_<a>`` or ``rule_based``."""
    env = cw.Crosswalk()
    if name == "rule_based":
        controller = cw.RuleBasedController()
        return lambda key, obs, theta=None: controller(obs, params)
    for index, accel in enumerate(params.accelerations):
        if name == f"accel_{accel:g}":
            return fixed_policy(env.action_space(params), index)
    raise ValueError(f"unknown policy {name!r}: one of {policy_names(params)}")


def crossing_metrics(result: EvalResult, params: cw.CrosswalkParams) -> dict:
    """The paper's metrics: outcome rates (fractions) and the mean time to cross (seconds)."""
    steps = result.mean_length("success")
    return {
        "crash": result.rate("crash"),
        "success": result.rate("success"),
        "timeout": result.rate("timeout"),
        # None (JSON null) when no episode succeeded
        "time_to_cross": None if math.isnan(steps) else steps * params.decision_period,
        "episodes": int(len(result.scores)),
    }


def baselines(episodes: int, out: Path, seed: int = 0) -> dict:
    env = cw.Crosswalk()
    key = jax.random.key(seed)
    names = policy_names(cw.train())
    results: dict = {name: {} for name in names}
    t0 = time.perf_counter()
    jobs = [(name, config) for name in names for config in CONFIGS]
    for i, (name, config) in enumerate(tqdm(jobs, desc="crosswalk baselines")):
        params = CONFIGS[config]()
        run = make_evaluator(env, params, make_policy(name, params), episodes, params.max_steps)
        results[name][config] = crossing_metrics(run(jax.random.fold_in(key, i)), params)
    payload = {
        **results,
        "settings": {
            "episodes": episodes,
            "seed": seed,
            "max_peds": cw.train().max_peds,
            "max_steps": cw.train().max_steps,
            "rule_based": _controller_settings(),
            "wall_time_s": time.perf_counter() - t0,
            "machine": machine(),
        },
    }
    write_json(out / "baselines.json", payload)
    return payload


def _controller_settings() -> dict:
    c = cw.RuleBasedController()
    return {f: getattr(c, f) for f in ("y_low", "y_high", "zone_x", "cautious_v", "margin")}


def print_table(payload: dict) -> None:
    print(
        f"{'policy':<12} {'config':<6} {'crash':>7} {'success':>8} {'timeout':>8} {'cross (s)':>10}"
    )
    for name, rows in payload.items():
        if name == "settings":
            continue
        for config, m in rows.items():
            print(
                f"{name:<12} {config:<6} {m['crash']:>7.3f} {m['success']:>8.3f} "
                f"{m['timeout']:>8.3f} {_seconds(m['time_to_cross']):>10}"
            )


def _seconds(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def render_episode(policy: str, out: Path, config: str = "eval", seed: int = 0) -> dict:
    params = CONFIGS[config]()
    env = cw.Crosswalk()
    episode = record_episode(
        jax.random.key(seed), env, params, make_policy(policy, params), params.max_steps
    )
    title = f"{policy}, {config} configuration, seed {seed}"
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"episode_{policy}_{config}_{seed}"
    fig = render.episode_strip(episode, params, frames=6, title=title)
    fig.savefig(stem.with_suffix(".png"), dpi=110)
    plt.close(fig)
    render.episode_gif(episode, params, stem.with_suffix(".gif"), title=title)
    outcome = next((f for f in ("crash", "success", "timeout") if episode.infos[f][-1]), None)
    return {
        "png": str(stem.with_suffix(".png")),
        "gif": str(stem.with_suffix(".gif")),
        "steps": episode.length,
        "outcome": outcome,
        "pedestrians": int(jnp.sum(episode.state(0).present)),
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.crosswalk",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("baselines", help="fixed-acceleration and rule-based policies")
    p.add_argument("--episodes", type=positive_int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    p = sub.add_parser("render", help="PNG strip and GIF of one episode")
    p.add_argument("--policy", default="rule_based", help="rule_based or accel_<a>, e.g. accel_-2")
    p.add_argument("--config", choices=sorted(CONFIGS), default="eval")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    if args.command == "baselines":
        payload = baselines(args.episodes, args.out, args.seed)
        print_table(payload)
        print(f"wrote {args.out / 'baselines.json'} ({payload['settings']['wall_time_s']:.0f} s)")
    else:
        if args.policy not in policy_names(cw.train()):
            parser.error(f"unknown --policy {args.policy!r}: one of {policy_names(cw.train())}")
        info = render_episode(args.policy, args.out, args.config, args.seed)
        print(f"{info['outcome']} after {info['steps']} steps, {info['pedestrians']} pedestrians")
        print(f"wrote {info['png']} and {info['gif']}")


if __name__ == "__main__":
    main()
