"""``teamdfa train``, ``teamdfa eval`` and ``teamdfa rollout`` (registered by ``verify/cli.py``).

* ``teamdfa train --scenario retrieve_flag --frames 1000000 -o runs/rf``: MAPPO
  (``--method`` picks ours or a baseline); resumes when ``-o`` holds a checkpoint.
  ``--seeds 0 1`` trains one candidate per seed side by side and keeps the one that
  validates best (:mod:`teamdfa.policies.select`).
* ``teamdfa eval runs/rf -o runs/rf/eval``: the scenario's paper tables as Markdown and
  JSON, and the learning curve as PNG.
* ``teamdfa rollout runs/rf --command "Find the blue flag, then ..."``: episodes from a
  natural-language command, behind the safety filter.

Torch is imported inside the handlers only (the CLI starts fast).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train``, ``eval`` and ``rollout`` to the ``teamdfa`` CLI."""
    train = subparsers.add_parser("train", help="train a team policy with MAPPO")
    train.add_argument(
        "--scenario",
        default="retrieve_flag",
        choices=["retrieve_flag", "multi_room", "search_rescue"],
    )
    train.add_argument("--tasks", nargs="*", default=None, help="library task ids (default: all)")
    train.add_argument(
        "--method", default="ours", choices=["ours", "vanilla-rl", "tuned-rewards", "no-language"]
    )
    train.add_argument("--frames", type=int, default=1_000_000, help="team frames")
    train.add_argument("--envs", type=int, default=64, help="scenario copies")
    train.add_argument("--distiller", default=None, help="distilled GRU folder (default: compile)")
    train.add_argument("--embedder", default="minilm", choices=["minilm", "hashing"])
    train.add_argument(
        "--init", default=None, metavar="CKPT", help="start from this policy checkpoint's weights"
    )
    train.add_argument("--seed", type=int, default=0)
    train.add_argument(
        "--seeds", type=int, nargs="+", default=None, metavar="S",
        help="train one candidate per seed side by side (one core each), keep the one with "
        "the best validation success in OUT; the others stay in OUT/seed-S",
    )  # fmt: skip
    train.add_argument(
        "--select-episodes", type=int, default=None, metavar="N",
        help="with --seeds: validation episodes per row (default 10)",
    )  # fmt: skip
    train.add_argument(
        "--select-seed", type=int, default=None, metavar="S",
        help="with --seeds: seed of the validation episodes (default 10007)",
    )  # fmt: skip
    train.add_argument(
        "--select-shield", action="store_true",
        help="with --seeds: validate behind the task shield (as 'teamdfa eval --shield')",
    )  # fmt: skip
    train.add_argument("--time-limit", type=float, default=None, help="seconds")
    _add_set(train, "scenario config overrides, e.g. n_robots=3")
    train.add_argument(
        "--config",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="MAPPOConfig overrides, e.g. gamma=0.9 segment_steps=128 gnn.hidden=32",
    )
    train.add_argument("-o", "--output", required=True, help="checkpoint and log folder")
    train.add_argument("--no-progress", action="store_true")
    train.set_defaults(handler=_train)

    evaluate = subparsers.add_parser(
        "eval", help="paper tables for a trained policy (several: side by side)"
    )
    evaluate.add_argument(
        "checkpoint",
        nargs="+",
        help="policy checkpoint folder; several (same scenario, e.g. ours and the "
        "baselines) also get a comparison table, bar chart and learning curves",
    )
    evaluate.add_argument(
        "-o",
        "--output",
        default=None,
        help="report folder (default: <first ckpt>/eval; with several, one subfolder each)",
    )
    evaluate.add_argument("--episodes", type=int, default=None, help="episodes per row")
    evaluate.add_argument("--seed", type=int, default=0)
    evaluate.add_argument(
        "--aggregate",
        default=None,
        help="event sharing of the GRU copies instead of the checkpoint's own: or, own, "
        "relay, relay-flood (e.g. an or-trained policy run with relay)",
    )
    evaluate.add_argument(
        "--shield",
        action="store_true",
        help="keep each robot out of the regions where it could fire an event its copy of "
        "the task automaton says is fatal (enforced by the safety filter)",
    )
    _add_filter(evaluate)
    _add_set(evaluate, "scenario settings over the checkpoint's, e.g. event_trigger=level")
    evaluate.add_argument("--no-progress", action="store_true")
    evaluate.set_defaults(handler=_eval)

    rollout = subparsers.add_parser("rollout", help="run a policy from a natural-language command")
    rollout.add_argument("checkpoint", help="policy checkpoint folder")
    rollout.add_argument("--command", required=True, help="the team's instruction")
    rollout.add_argument("--robots", type=int, default=None)
    rollout.add_argument("--episodes", type=int, default=1)
    rollout.add_argument("--steps", type=int, default=400)
    rollout.add_argument("--seed", type=int, default=0)
    filtering = rollout.add_mutually_exclusive_group()
    filtering.add_argument("--no-filter", action="store_true", help="disable the safety filter")
    _add_filter(filtering)
    rollout.add_argument(
        "--shield", action="store_true", help="add the task shield (see `teamdfa eval --shield`)"
    )
    _add_set(rollout, "scenario settings over the checkpoint's, e.g. event_trigger=level")
    rollout.set_defaults(handler=_rollout)


def _add_filter(parser) -> None:
    """``--filter``: how the safety filter is solved (``SafetyConfig.mode``)."""
    parser.add_argument(
        "--filter",
        choices=("centralized", "decentralized"),
        default="centralized",
        help="solve the safety filter as one QP for the team, or one per robot with its "
        "neighbours (default: centralized)",
    )


def _add_set(parser: argparse.ArgumentParser, text: str) -> None:
    """The ``--set KEY=VALUE ...`` scenario settings (read by :func:`_overrides`)."""
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help=text)


def _overrides(items: list[str]) -> tuple[tuple[str, object], ...]:
    import json

    from teamdfa.verify.cli import CommandError

    pairs = []
    for item in items:
        if "=" not in item:
            raise CommandError(f"--set expects KEY=VALUE, got {item!r}")
        key, text = item.split("=", 1)
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        pairs.append((key, value))
    return tuple(pairs)


def _train_config(items: list[str]) -> dict:
    """``--config KEY=VALUE`` pairs as MAPPOConfig keyword arguments (``gnn.KEY`` nests)."""
    import dataclasses

    from teamdfa.verify.cli import CommandError

    from .gnn import GNNConfig, GNNError
    from .mappo import MAPPOConfig

    fields = {f.name for f in dataclasses.fields(MAPPOConfig)} - {"gnn"}
    gnn_fields = {f.name for f in dataclasses.fields(GNNConfig)}
    switches = {  # a string such as "maybe" would pass as True
        prefix + f.name
        for prefix, config in (("", MAPPOConfig), ("gnn.", GNNConfig))
        for f in dataclasses.fields(config)
        if f.type in ("bool", bool)
    }
    kwargs: dict = {}
    gnn: dict = {}
    for key, value in _overrides(items):
        if key in switches and not isinstance(value, bool):
            raise CommandError(f"--config: {key} expects true or false, got {value!r}")
        if key.startswith("gnn."):
            name = key[4:]
            if name not in gnn_fields:
                raise CommandError(f"--config: unknown GNNConfig field {name!r}")
            gnn[name] = value
        elif key in fields:
            kwargs[key] = value
        else:
            raise CommandError(f"--config: unknown MAPPOConfig field {key!r}")
    if gnn:
        try:
            kwargs["gnn"] = GNNConfig(**gnn)
        except (GNNError, TypeError, ValueError) as error:
            raise CommandError(f"--config: {error}") from None
    return kwargs


def _train(args: argparse.Namespace) -> int:
    from teamdfa.verify.cli import CommandError, emit

    from .mappo import MAPPOConfig, train

    settings = dict(
        scenario=args.scenario,
        tasks=tuple(args.tasks or ()),
        method=args.method,
        total_frames=args.frames,
        n_envs=args.envs,
        distiller=args.distiller,
        embedder=args.embedder,
        init=args.init,
        seed=args.seed,
        time_limit_s=args.time_limit,
        env_overrides=_overrides(args.set),
        log_dir=args.output,
        progress=not args.no_progress and not args.json,
    )
    extra = _train_config(args.config)
    clash = sorted(set(extra) & set(settings))
    if clash:
        raise CommandError(f"--config sets {clash}, which have their own flags")
    cfg = MAPPOConfig(**settings, **extra)
    if args.seeds is not None:
        return _train_seeds(args, cfg)
    given = [
        flag
        for flag, value in (
            ("--select-episodes", args.select_episodes),
            ("--select-seed", args.select_seed),
            ("--select-shield", args.select_shield or None),
        )
        if value is not None
    ]
    if given:
        raise CommandError(f"{', '.join(given)} only apply with --seeds")
    result = train(cfg)
    last = result.history[-1] if result.history else {}
    data = {
        "checkpoint": result.checkpoint,
        "frames": result.frames,
        "wall_s": result.wall_s,
        "frames_per_s": result.frames_per_s,
        "last": last,
    }
    emit(
        args,
        f"trained {result.frames:,} frames in {result.wall_s:.0f} s "
        f"({result.frames_per_s:,.0f} frames/s) -> {result.checkpoint}",
        data,
    )
    return 0


def _train_seeds(args: argparse.Namespace, cfg) -> int:
    from teamdfa.verify.cli import CommandError, emit

    from .select import VALIDATION_SEED, train_seeds

    if args.seed != 0:
        raise CommandError("--seed and --seeds are exclusive (each candidate has its seed)")
    quiet = args.no_progress or args.json

    def report(c) -> None:
        if not quiet:
            if c.error is not None:
                print(f"seed {c.seed}: failed: {c.error}", file=sys.stderr)
            else:
                print(
                    f"seed {c.seed}: {c.frames:,} frames in {c.wall_s:.0f} s, validation "
                    f"success {c.success:.3f} (worst row {c.worst:.2f})",
                    file=sys.stderr,
                )

    seed = VALIDATION_SEED if args.select_seed is None else args.select_seed
    selection = train_seeds(
        cfg,
        args.seeds,
        args.output,
        episodes=10 if args.select_episodes is None else args.select_episodes,
        validation_seed=seed,
        shield=args.select_shield,
        progress=not quiet,
        on_candidate=report,
    )
    data = selection.to_dict()
    lines = [
        f"seed {c.seed}: "
        + (f"failed: {c.error}" if c.error else f"validation {c.success:.3f} worst {c.worst:.2f}")
        for c in selection.candidates
    ]
    lines.append(
        f"kept seed {selection.chosen.seed} -> {selection.output} "
        f"({selection.wall_s:.0f} s for {len(selection.candidates)} seeds)"
    )
    emit(args, "\n".join(lines), data)
    return 0


def _eval(args: argparse.Namespace) -> int:
    from teamdfa.verify.cli import emit, progress_bar

    from .evaluate import (
        REPORTS,
        plot_comparison,
        plot_learning_curves,
        write_comparison,
        write_report,
    )
    from .mappo import TrainError, load_policy

    checkpoints = list(args.checkpoint)
    loaded = [load_policy(c) for c in checkpoints]
    if args.aggregate is not None:
        for item in loaded:  # validated by MAPPOConfig
            item.config = dataclasses.replace(item.config, aggregate=args.aggregate)
    if args.set:
        from teamdfa.envs import make_config

        for item in loaded:
            settings = dict(item.config.env_overrides) | dict(_overrides(args.set))
            make_config(item.config.scenario, **settings)  # names a bad key or value now
            item.config = dataclasses.replace(item.config, env_overrides=tuple(settings.items()))
    scenarios = {item.config.scenario for item in loaded}
    if len(scenarios) > 1:
        raise TrainError(f"eval compares checkpoints of one scenario, got {sorted(scenarios)}")
    scenario = scenarios.pop()
    output = Path(args.output or Path(checkpoints[0]) / "eval")
    labels = _labels(checkpoints, loaded)
    kwargs = {"seed": args.seed, "shield": args.shield, "safety_mode": args.filter}
    if args.episodes is not None:
        kwargs["episodes"] = args.episodes
    reports, markdowns = {}, []
    for label, item, checkpoint in zip(labels, loaded, checkpoints, strict=True):
        folder = output if len(loaded) == 1 else output / label
        bars = []

        def progress(done: int, total: int, label: str = label, bars: list = bars) -> None:
            if not bars:
                quiet = args.no_progress or args.json
                bars.append(progress_bar(f"eval {label}", total, enabled=not quiet))
            bars[0].update(done)

        try:
            reports[label] = REPORTS[scenario](item, **kwargs, progress=progress)
        finally:
            for bar in bars:
                bar.close()
        run = {
            "checkpoint": str(checkpoint),
            "seed": args.seed,
            "aggregate": item.config.aggregate,
            "shield": bool(args.shield),
            "filter": args.filter,
            "scenario settings": dict(item.config.env_overrides),
        }
        markdowns.append(write_report(reports[label], folder, scenario, run))
    runs = {
        label: c
        for label, c in zip(labels, checkpoints, strict=True)
        if (Path(c) / "scalars.csv").is_file()
    }
    plots = []
    if runs:
        for metric in ("success_rate", "episode_return"):
            plots.append(str(plot_learning_curves(runs, output / f"learning_{metric}.png", metric)))
    data = {"report": str(markdowns[0]), "plots": plots}
    text = markdowns[0].read_text()
    if len(loaded) > 1:
        comparison = write_comparison(reports, output, "comparison")
        plots.append(str(plot_comparison(reports, output / "comparison.png", scenario)))
        data.update(reports=[str(m) for m in markdowns], comparison=str(comparison))
        text = comparison.read_text()
    emit(args, text, data)
    return 0


def _labels(checkpoints, loaded) -> list[str]:
    """One label per checkpoint: its method, or the folder name where methods repeat."""
    methods = [item.config.method for item in loaded]
    if len(set(methods)) == len(methods):
        return methods
    names = [Path(c).name for c in checkpoints]
    return names if len(set(names)) == len(names) else [f"{i}-{n}" for i, n in enumerate(names)]


def _rollout(args: argparse.Namespace) -> int:
    from teamdfa.verify.cli import emit

    from .rollout import rollout_command

    stats = rollout_command(
        args.command,
        args.checkpoint,
        n_robots=args.robots,
        n_episodes=args.episodes,
        max_steps=args.steps,
        seed=args.seed,
        safety=not args.no_filter,
        shield=args.shield,
        env_overrides=dict(_overrides(args.set)),
        safety_mode=args.filter,
    )
    changes = stats.subtask_changes()
    data = {
        "success": stats.success.tolist(),
        "steps": stats.steps.tolist(),
        "contacts_per_1000": stats.contacts_per_1000,
        "subtasks_robot0": changes,
    }
    lines = [
        f"success {stats.success_rate:.0%} over {len(stats.success)} episode(s), "
        f"contacts/1000 robot-steps {stats.contacts_per_1000:.2f}"
    ]
    lines += [f"  step {k:4d}: {s}" for k, s in changes]
    emit(args, "\n".join(lines), data)
    return 0
