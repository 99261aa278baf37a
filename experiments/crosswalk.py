"""Occluded crosswalk experiments.

``python -m experiments.crosswalk baselines --episodes 2000 --out DIR``: the constant-acceleration
policies and the rule-based controller in the training and evaluation configurations; writes
``DIR/baselines.json`` with collision / success / time-out rates (fractions) and the mean time
to cross (seconds, over successful episodes).

``python -m experiments.crosswalk render --policy rule_based --out DIR``: one episode of a
policy as a strip of frames (PNG) and an animated GIF; ``--checkpoint PATH`` renders a saved
network instead (any checkpoint of F2-F5; ``--fuse sum|min`` for a single-pedestrian network
as its decomposition on the full problem). ``evaluate --checkpoint PATH [--episodes N]``: a
saved network's collision / success / time-out rates and time to cross.

``python -m experiments.crosswalk single --seeds 5 --budget 500000 --out DIR [--eval-every N]``:
the single-pedestrian Q-network (the local problem of the decomposition; k = 4 history, 16
inputs, 2 x 32, dueling) trained by DQN with the crosswalk hyperparameters (exploration 0.5 /
0.01), one run per seed, the runs trained at once (each its own program: ``sweep``'s ``map``
mode), evaluated every 20k samples (``--eval-every``) on 1000 episodes of the single-pedestrian
evaluation configuration. Writes ``DIR/single.json`` and ``DIR/checkpoints/``. Each run's
snapshot of its best in-program evaluation is saved and reported, scored again on 1000 new
evaluation episodes (``--select best``, the default, as the paper's released DQN code restored
its best network); ``--select final`` keeps the last network instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from dcjax import distributed, dqn, presets, sweep
from dcjax.evaluate import fixed_policy, make_evaluator, record_episode, switch_policy
from envs_jax import crosswalk as cw
from envs_jax import render
from envs_jax.crosswalk_controller import RuleBasedController
from experiments import plotting
from experiments.common import (
    command,
    holds_out,
    join_processes,
    machine,
    mean_stderr,
    out_dir,
    positive_int,
    use_all_cores,
    write_json,
)
from experiments.crosswalk_methods import load_q
from experiments.crosswalk_problem import (
    chosen_metrics,
    crossing_metrics,
    history_env,
    network_for,
)
from experiments.training import (
    SELECTIONS,
    check_select,
    discard_state,
    train_and_save,
)

CONFIGS = {"train": cw.train, "eval": cw.evaluation}
ENV_FROM_CHECKPOINT = cw.ENV_HELP + "; with --checkpoint, by default the one it was trained in"


def policy_names(params: cw.CrosswalkParams) -> list[str]:
    return [f"accel_{a:g}" for a in params.accelerations] + ["rule_based"]


def make_policy(name: str, params: cw.CrosswalkParams):
    """A policy ``(key, obs, theta) -> action index`` by name: ``accel_<a>`` or ``rule_based``."""
    env = cw.Crosswalk()
    if name == "rule_based":
        controller = RuleBasedController()
        return lambda key, obs, theta=None: controller(obs, params)
    for index, accel in enumerate(params.accelerations):
        if name == f"accel_{accel:g}":
            return fixed_policy(env.action_space(params), index)
    raise ValueError(f"unknown policy {name!r}: one of {policy_names(params)}")


def baselines(episodes: int, out: Path, seed: int = 0, env_name: str = cw.DEFAULT_ENV) -> dict:
    env = cw.Crosswalk()
    key = jax.random.key(seed)
    names = policy_names(cw.train())
    results: dict = {name: {} for name in names}
    t0 = time.perf_counter()
    # One compiled evaluator per configuration, switching between the policies by index: two
    # compilations instead of one per policy and configuration.
    placeholders = (None,) * len(names)
    evaluators = {}
    for config, make_params in CONFIGS.items():
        params = make_params(env_name)
        policy = switch_policy(*(make_policy(name, params) for name in names))
        evaluators[config] = params, make_evaluator(env, params, policy, episodes, params.max_steps)
    jobs = [(p, config) for p in range(len(names)) for config in CONFIGS]
    for i, (p, config) in enumerate(tqdm(jobs, desc="crosswalk baselines")):
        params, run = evaluators[config]
        result = run(jax.random.fold_in(key, i), (jnp.int32(p), placeholders))
        results[names[p]][config] = crossing_metrics(result, params)
    payload = {
        **results,
        "settings": {
            "episodes": episodes,
            "seed": seed,
            "env": env_name,
            "max_peds": cw.train(env_name).max_peds,
            "max_steps": cw.train(env_name).max_steps,
            "rule_based": _controller_settings(),
            "wall_time_s": time.perf_counter() - t0,
            "machine": machine(),
        },
    }
    write_json(out / "baselines.json", payload)
    return payload


def _controller_settings() -> dict:
    return dataclasses.asdict(RuleBasedController())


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


@holds_out
def single(
    seeds: int,
    budget: int,
    out: Path,
    num_envs: int = 16,
    eval_every: int | None = None,
    select: str = "best",
    env_name: str = cw.DEFAULT_ENV,
) -> dict:
    """``env_name``: the environment preset (``envs_jax.crosswalk.ENVS``).

    ``eval_every``: samples between the in-program evaluations (None: the crosswalk
    configuration's 20000); it must divide ``budget``.

    ``select``: which network of each run is saved and reported. ``"best"`` (default): the one
    of the in-program evaluation with the highest mean return (the latest among ties;
    ``DQNConfig.keep_best``), as the paper's released training script did (``training.py``'s
    ``SELECTIONS`` has the details); it is scored again on 1000 new evaluation episodes (those
    of ``evaluate --checkpoint`` with its default seed 0), since the score it was chosen by is
    biased upwards by the choice. ``"final"``: the last one, scored by its in-program
    evaluation."""
    check_select(select)
    train_params = cw.single_pedestrian("train", env_name)
    eval_params = cw.single_pedestrian("eval", env_name)
    env, qmodel, network = network_for(train_params, presets.CROSSWALK_HIDDEN["single"])
    # So that `evaluate` and `render` reload it, in its environment.
    network = {**network, "method": "single", "env": env_name}
    every = {} if eval_every is None else {"eval_every": eval_every}
    config = presets.crosswalk_config(
        budget,
        num_envs=num_envs,
        keep_best=select == "best",
        eval_max_steps=eval_params.max_steps,
        **every,
    )
    trainer = dqn.make_train(config, env, qmodel, train_params, eval_params)
    hp = presets.CROSSWALK_HPARAMS["single"]
    run_seeds, hparams, settings = sweep.grid(hp, seeds)
    env_note = {"env": f"crosswalk single_pedestrian('train', {env_name!r}), k = 4"}
    trained = train_and_save(
        trainer,
        run_seeds,
        hparams,
        settings,
        out,
        "crosswalk_single",
        network,
        lambda r: chosen_metrics(r, trainer, eval_params, select, config.eval_episodes),
        env_note,
    )
    result, per_seed, paths = trained.result, trained.scores, trained.checkpoints
    summary = {}
    for key in ("crash", "success", "timeout", "time_to_cross"):
        summary[key] = mean_stderr([m[key] for m in per_seed if m[key] is not None])
    curves = {
        "samples": result.metrics["samples"][0].tolist(),
        **{
            f"{k}_mean": np.mean(result.metrics[f"eval_rate_{k}"], axis=0).tolist()
            for k in ("crash", "success", "timeout")
        },
    }
    payload = {
        "per_seed": per_seed,
        "seeds": run_seeds,
        **summary,
        "curves": curves,
        "samples": budget,
        "checkpoints": paths,
        "settings": {
            "evaluation": "single-pedestrian evaluation configuration, 1000 episodes, greedy",
            "select": select,
            "scored_by": (
                "the last in-program evaluation"
                if select == "final"
                else "1000 new evaluation episodes (key 0) of the best in-program snapshot"
            ),
            "num_envs": num_envs,
            "dqn": dataclasses.asdict(config),
            "hparams": {
                "lr": hp.lr,
                "exploration_fraction": hp.exploration_fraction,
                "eps_end": hp.eps_end,
            },
            "network": network,
            "wall_time_s": trained.wall_time_s,
            "machine": machine(),
        },
    }
    write_json(out / "single.json", payload)
    discard_state(out, "crosswalk_single")
    return payload


def _seconds(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def evaluate_checkpoint(
    checkpoint: Path,
    episodes: int = 1000,
    fuse: str | None = None,
    seed: int = 0,
    env_name: str | None = None,
) -> dict:
    """A saved network's crossing metrics on its problem's evaluation configuration, in the
    environment it was trained in unless ``env_name`` says otherwise."""
    saved = load_q(checkpoint, fuse, env_name)
    act = lambda key, obs, theta=None: jnp.argmax(saved.q(obs)).astype(jnp.int32)
    run = make_evaluator(history_env(), saved.params, act, episodes, saved.params.max_steps)
    metrics = crossing_metrics(run(jax.random.key(seed)), saved.params)
    return {"method": saved.method, "env": saved.env, **metrics}


def render_episode(
    policy: str,
    out: Path,
    config: str = "eval",
    seed: int = 0,
    checkpoint: Path | None = None,
    fuse: str | None = None,
    env_name: str | None = None,
) -> dict:
    """One episode as a PNG strip and a GIF: a named baseline policy, or a saved network
    (``checkpoint``; a single-pedestrian network acts alone, or fused by ``fuse`` over the
    ten slots of the full problem). ``env_name``: the environment preset (default: ``paper``,
    or the one a checkpoint was trained in)."""
    if checkpoint is None:
        env_name = env_name or cw.DEFAULT_ENV
        params = CONFIGS[config](env_name)
        env = cw.Crosswalk()
        act = make_policy(policy, params)
        label = policy
    else:
        saved = load_q(checkpoint, fuse, env_name)
        params, env_name = saved.params, saved.env
        if config == "train":
            single = params.max_peds == 1
            params = cw.single_pedestrian("train", env_name) if single else cw.train(env_name)
        env = history_env()
        act = lambda key, obs, theta=None: jnp.argmax(saved.q(obs)).astype(jnp.int32)
        label = Path(checkpoint).stem + (f"_{saved.method}" if fuse else "")
    episode = record_episode(jax.random.key(seed), env, params, act, params.max_steps)
    if checkpoint is not None:  # draw the crosswalk state inside the k-Markov wrapper
        episode = dataclasses.replace(episode, states=episode.states.inner)
    title = f"{label}, {env_name} {config} configuration, seed {seed}"
    out.mkdir(parents=True, exist_ok=True)
    stem = out / f"episode_{label}_{env_name}_{config}_{seed}"
    fig = render.episode_strip(episode, params, frames=6, title=title)
    plotting.save(fig, stem.with_suffix(".png"), dpi=110)
    if distributed.is_writer():
        render.episode_gif(episode, params, stem.with_suffix(".gif"), title=title)
    outcome = next((f for f in ("crash", "success", "timeout") if episode.infos[f][-1]), None)
    return {
        "png": str(stem.with_suffix(".png")),
        "gif": str(stem.with_suffix(".gif")),
        "steps": episode.length,
        "outcome": outcome,
        "pedestrians": int(jnp.sum(episode.state(0).present)),
        # Everyone who was on the scene at some point: the initial ones and the newcomers.
        "appeared": int(np.sum(np.diff(np.asarray(episode.states.present, int), axis=0) > 0)),
    }


@command
def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.crosswalk",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("baselines", help="fixed-acceleration and rule-based policies")
    p.add_argument("--env", choices=sorted(cw.ENVS), default=cw.DEFAULT_ENV, help=cw.ENV_HELP)
    p.add_argument("--episodes", type=positive_int, default=2000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=out_dir, required=True)
    p = sub.add_parser("render", help="PNG strip and GIF of one episode")
    p.add_argument("--env", choices=sorted(cw.ENVS), default=None, help=ENV_FROM_CHECKPOINT)
    p.add_argument("--policy", default="rule_based", help="rule_based or accel_<a>, e.g. accel_-2")
    p.add_argument("--checkpoint", type=Path, default=None, help="a saved network instead")
    p.add_argument(
        "--fuse",
        choices=("sum", "min"),
        default=None,
        help="with a single-pedestrian checkpoint: its max-sum / max-min decomposition",
    )
    p.add_argument("--config", choices=sorted(CONFIGS), default="eval")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=out_dir, required=True)
    p = sub.add_parser("evaluate", help="a saved network on the evaluation configuration")
    p.add_argument("--env", choices=sorted(cw.ENVS), default=None, help=ENV_FROM_CHECKPOINT)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--episodes", type=positive_int, default=1000)
    p.add_argument("--fuse", choices=("sum", "min"), default=None)
    p.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("single", help="train the single-pedestrian network, several seeds")
    p.add_argument("--env", choices=sorted(cw.ENVS), default=cw.DEFAULT_ENV, help=cw.ENV_HELP)
    p.add_argument("--seeds", type=positive_int, default=5)
    p.add_argument("--budget", type=positive_int, default=500_000, help="samples per run")
    p.add_argument("--num-envs", type=positive_int, default=16)
    p.add_argument(
        "--eval-every",
        type=positive_int,
        default=None,
        help="samples between evaluations, a divisor of --budget (default: 20000)",
    )
    p.add_argument(
        "--select",
        choices=SELECTIONS,
        default="best",
        help="the network saved and reported: the snapshot of the best in-program evaluation, "
        "scored again on new episodes (default, as the paper's released DQN code), or the "
        "last one",
    )
    p.add_argument("--out", type=out_dir, required=True)
    distributed.add_arguments(parser)
    args = parser.parse_args(argv)

    if args.command == "single":
        try:
            payload = single(
                args.seeds,
                args.budget,
                args.out,
                args.num_envs,
                args.eval_every,
                args.select,
                args.env,
            )
        except ValueError as err:  # invalid budget / eval_every / num_envs, before compiling
            parser.error(str(err))
        for i, m in enumerate(payload["per_seed"]):
            print(
                f"seed {i}: crash {m['crash']:.3f} success {m['success']:.3f} "
                f"timeout {m['timeout']:.3f} time to cross {_seconds(m['time_to_cross'])}"
            )
        print(
            f"mean crash {payload['crash']['mean']:.3f}, success "
            f"{payload['success']['mean']:.3f}; wall time "
            f"{payload['settings']['wall_time_s']:.0f} s"
        )
        print(f"wrote {args.out / 'single.json'}")
    elif args.command == "evaluate":
        try:
            m = evaluate_checkpoint(args.checkpoint, args.episodes, args.fuse, args.seed, args.env)
        except (FileNotFoundError, ValueError) as err:
            parser.error(str(err))
        print(
            f"{m['method']} ({m['env']}): crash {m['crash']:.3f} success {m['success']:.3f} "
            f"timeout {m['timeout']:.3f} time to cross {_seconds(m['time_to_cross'])} s "
            f"({m['episodes']} episodes)"
        )
    elif args.command == "baselines":
        payload = baselines(args.episodes, args.out, args.seed, args.env)
        print_table(payload)
        print(f"wrote {args.out / 'baselines.json'} ({payload['settings']['wall_time_s']:.0f} s)")
    else:
        if args.checkpoint is None and args.policy not in policy_names(cw.train()):
            parser.error(f"unknown --policy {args.policy!r}: one of {policy_names(cw.train())}")
        try:
            info = render_episode(
                args.policy, args.out, args.config, args.seed, args.checkpoint, args.fuse, args.env
            )
        except (FileNotFoundError, ValueError) as err:  # a missing or foreign checkpoint
            parser.error(str(err))
        print(
            f"{info['outcome']} after {info['steps']} steps, {info['pedestrians']} pedestrians "
            f"at the start, {info['appeared']} appeared"
        )
        print(f"wrote {info['png']} and {info['gif']}")


if __name__ == "__main__":
    join_processes()  # several processes: before JAX starts
    use_all_cores()
    main()
