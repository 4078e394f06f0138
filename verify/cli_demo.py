"""``teamdfa demo``: the whole pipeline on the built-in task library, resumable.

Stages, each also its own subcommand (run here in-process with the same arguments):

1. ``library``: the built-in task library, every spec written as JSON and DOT;
2. ``dataset``: ``teamdfa dataset build`` (random walks + MiniLM embeddings);
3. ``distill``: ``teamdfa distill`` with a time budget (a fresh GRU, from scratch);
4. ``verify``: ``teamdfa verify`` of the fresh GRU against the task specs (one task per
   family by default, ``--all-tasks`` for the library), and of the shipped pretrained GRU
   when the package has one (the verdict tables);
5. ``certify-ternary``: ``teamdfa verify --certify`` of the shipped ternary distiller on
   the same tasks: certificates for every word length, or the counterexample word;
6. ``team``, ``team-sar``: the shipped team policies with the safety filter on
   retrieve-the-flag with random ``Flag lost`` disruptions and on search-and-rescue
   (episode GIF, trajectory PNG, ``team.json`` each; :data:`TEAMS`);
7. ``report``: ``README.md`` in the output folder linking every table and picture.

A stage whose inputs (arguments, upstream outputs, package version) are unchanged is
skipped (:mod:`teamdfa.verify.pipeline`), so a re-run is quick and an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .cli import EXIT_BAD_INPUT, EXIT_OK, CommandError, emit

__all__ = ["DEFAULT_TASKS", "TEAMS", "TeamRun", "register", "run_demo"]

#: One task per family: verifying all 27 against a GRU that is not exact takes 10-50 s
#: a task (extraction explores a state space that never closes), too long for a demo.
DEFAULT_TASKS = ("T2", "multi-room", "retrieve-flag/blue", "retrieve-flag/blue-green", "sar/either")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``teamdfa demo``."""
    parser = subparsers.add_parser("demo", help="the whole pipeline on the built-in library")
    parser.add_argument("-o", "--output", default="report", help="report folder")
    parser.add_argument(
        "--distill-seconds", type=float, default=90.0, help="time budget of the fresh GRU"
    )
    parser.add_argument("--samples", type=int, default=500, help="statistical check words")
    parser.add_argument("--depth", type=int, default=3, help="bounded check depth")
    parser.add_argument(
        "--embedder", choices=["minilm", "hashing"], default="minilm", help="sentence embedder"
    )
    parser.add_argument(
        "--task", action="append", default=None, metavar="ID",
        help=f"verify these library tasks (repeatable; default: one per family, "
        f"{', '.join(DEFAULT_TASKS)})",
    )  # fmt: skip
    parser.add_argument("--all-tasks", action="store_true", help="verify every library task")
    parser.add_argument(
        "--no-shipped", action="store_true", help="do not verify the shipped pretrained GRU"
    )
    parser.add_argument("--force", action="store_true", help="re-run every stage")
    parser.add_argument("--no-progress", action="store_true")
    parser.set_defaults(handler=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    summary = run_demo(
        args.output,
        distill_seconds=args.distill_seconds,
        samples=args.samples,
        depth=args.depth,
        embedder=args.embedder,
        tasks=None if args.all_tasks else (args.task or list(DEFAULT_TASKS)),
        shipped=not args.no_shipped,
        force=args.force,
        progress=not args.no_progress,
    )
    emit(args, lambda: _human(summary), summary)
    return EXIT_OK


def run_demo(
    output: str | Path,
    *,
    distill_seconds: float = 90.0,
    samples: int = 500,
    depth: int = 3,
    embedder: str = "minilm",
    tasks: list[str] | None = None,
    shipped: bool = True,
    force: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or resume) every stage into ``output``; returns the stages' summaries."""
    from importlib.metadata import version

    from .pipeline import Pipeline

    root = Path(output)
    pipe = Pipeline(root, force=force)
    base = {"teamdfa": version("teamdfa")}
    quiet = [] if progress else ["--no-progress"]
    summary: dict[str, Any] = {"output": str(root.resolve())}

    summary["library"] = pipe.run("library", base, _library_stage)
    library_hash = pipe.output_digest("library")

    dataset_args = {"embedder": embedder, "library": library_hash, **base}
    summary["dataset"] = pipe.run(
        "dataset",
        dataset_args,
        lambda folder: _cli(
            ["dataset", "build", "-o", str(folder), "--embedder", embedder, "--tokens", *quiet]
        ),
    )
    dataset = root / "dataset"

    distill_args = {"seconds": distill_seconds, "data": pipe.output_digest("dataset"), **base}
    summary["distill"] = pipe.run(
        "distill",
        distill_args,
        lambda folder: _cli(
            [
                "distill", str(dataset), "-o", str(folder), "--encoder", "tokens",
                "--hidden", "128", "--command-hidden", "96", "--command-dim", "32",
                "--threads", "1", "--time-limit", str(distill_seconds),
                "--plot", str(folder / "rollouts.png"), *quiet,
            ]
        ),
    )  # fmt: skip

    models = {"fresh": root / "distill"}
    pretrained = _shipped_distiller() if shipped else None
    if pretrained is not None:
        models["shipped"] = pretrained
    only = [item for task in tasks or () for item in ("--task", task)]
    verdicts: dict[str, Any] = {}
    for name, model in models.items():
        model_hash = pipe.output_digest("distill") if name == "fresh" else _tree(model)
        stage_args = {
            "model": model_hash, "samples": samples, "depth": depth, "tasks": tasks, **base
        }  # fmt: skip

        # Each model is verified on the embeddings it was trained on (the shipped one
        # on MiniLM's, whatever --embedder chose for the fresh dataset).
        own = embedder if name == "fresh" else _model_embedder(model, embedder)
        stage_args["embedder"] = own

        def verify(folder: Path, model: Path = model, own: str = own) -> dict[str, Any]:
            report = _cli(
                [
                    "verify", str(model), "builtin", "--samples", str(samples),
                    "--depth", str(depth), "--embedder", own, "--method", "lstar",
                    "--long-factors", "10", "--report", str(folder), *only, *quiet,
                ],
                allow=(0, 1),
            )  # fmt: skip
            return _verdict_summary(report)

        verdicts[name] = pipe.run(f"verify-{name}", stage_args, verify)
    summary["verify"] = verdicts

    ternary = _shipped_distiller("distiller-ternary") if shipped else None
    if ternary is not None:
        own = _model_embedder(ternary, embedder)
        certify_args = {"model": _tree(ternary), "tasks": tasks, "embedder": own, **base}
        summary["certify"] = pipe.run(
            "certify-ternary", certify_args,
            lambda folder: _certify_stage(folder, ternary, own, only, quiet),
        )  # fmt: skip

    teams: dict[str, Any] = {}
    for run in TEAMS if shipped else ():
        policy = _shipped_policy(run.policy)
        if policy is None:
            continue
        team_args = {"policy": _tree(policy), "run": repr(run), **base}
        teams[run.scenario] = pipe.run(
            run.stage, team_args, lambda folder, p=policy, r=run: _team_stage(folder, p, r)
        )
    if teams:
        summary["teams"] = teams

    summary["report"] = pipe.run(
        "report",
        {"stages": {k: v.input_hash for k, v in pipe.records.items()}},
        lambda folder: _write_report(root, summary),
    )
    return summary


# ---------------------------------------------------------------------------- stages
def _library_stage(folder: Path) -> dict[str, Any]:
    from teamdfa.automata.io import to_dot
    from teamdfa.automata.library import load_library

    library = load_library()
    specs = folder / "specs"
    specs.mkdir(exist_ok=True)
    families: dict[str, int] = {}
    for task in library.tasks:
        stem = task.id.replace("/", "__")
        (specs / f"{stem}.json").write_text(task.to_spec())
        (specs / f"{stem}.dot").write_text(to_dot(task.dfa))
        families[task.family] = families.get(task.family, 0) + 1
    return {
        "tasks": len(library.tasks),
        "families": families,
        "version": library.version,
        "hash": library.library_hash(),
    }


def _cli(argv: list[str], *, allow: tuple[int, ...] = (0,)) -> dict[str, Any]:
    """Run a teamdfa subcommand in-process with ``--json``; its parsed JSON output."""
    from .cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main([*argv, "--json"])
    if code not in allow:
        raise CommandError(f"'teamdfa {' '.join(argv[:2])}' failed with exit code {code}")
    text = out.getvalue().strip()
    try:
        return json.loads(text) if text else {}
    except ValueError:
        return {"output": text}


def _certify_stage(folder: Path, model: Path, embedder: str, only, quiet) -> dict[str, Any]:
    """Certificates of the shipped ternary distiller (every word length), one JSON per
    certified task in ``folder/certificates``; for the others the failure (a real
    counterexample word where the search met a wrong grid point)."""
    report = _cli(
        [
            "verify", str(model), "builtin", "--samples", "200", "--depth", "2",
            "--embedder", embedder, "--long-factors", "10", "--certify",
            "--certify-max-radius", "0", "--certificates", str(folder / "certificates"),
            "--report", str(folder), *only, *quiet,
        ],
        allow=(0, 1),
    )  # fmt: skip
    results = report.get("certification", {}).get("results", [])
    failures = {}
    for r in results:
        failure = r.get("failure")
        if not r.get("certified") and failure:
            word = failure.get("word")
            failures[r["task_id"]] = failure["reason"] + (
                f": {' . '.join(word)}" if word else f" at {failure.get('state')!r}"
            )
    return {
        "certified": sum(bool(r.get("certified")) for r in results),
        "tasks": len(results),
        "certified_tasks": [r["task_id"] for r in results if r.get("certified")],
        "failures": failures,
        "seconds": [round(r.get("seconds", 0.0), 2) for r in results],
        "verified": _verdict_summary(report)["verified"],
    }


def _verdict_summary(report: dict[str, Any]) -> dict[str, Any]:
    tasks = report.get("tasks", [])
    verified = [t.get("task_id") for t in tasks if t.get("status") == "verified"]
    failed = [t.get("task_id") for t in tasks if t.get("status") != "verified"]
    return {
        "verified": len(verified),
        "tasks": len(tasks),
        "failed": failed,
        "all_verified": report.get("all_verified", False),
    }


@dataclass(frozen=True)
class TeamRun:
    """One rollout of a shipped team policy in the demo's team stages."""

    stage: str
    """Pipeline stage and folder name."""
    policy: str
    """Folder of the policy under ``teamdfa/policies/pretrained/``."""
    scenario: str
    """The scenario the policy drives."""
    command: str
    """The team's natural-language command."""
    steps: int
    """Step budget per episode."""
    episodes: int = 8
    """Episodes (one batch)."""
    env_overrides: tuple[tuple[str, Any], ...] = ()
    """Scenario settings of the rollout (disruptions)."""
    note: str = ""
    """What the rollout shows, for the report."""


#: The team stages: each shipped policy on a library command with the safety filter on.
TEAMS = (
    TeamRun(
        "team",
        "retrieve-flag",
        "retrieve_flag",
        "Find the blue flag, and bring it to the switch.",
        steps=400,
        env_overrides=(("flag_lost_prob", 0.005),),
        note="random `Flag lost` disruptions (p = 0.005 per step)",
    ),
    TeamRun(
        "team-sar",
        "search-rescue",
        "search_rescue",
        "Find both casualties and bring each one to its medical bay, in any order.",
        steps=800,
        note="2 scouts and 2 carriers, a lift needs both carriers; the paper's 800-step budget",
    ),
)


def _team_stage(
    folder: Path,
    policy: Path,
    run: TeamRun = TEAMS[0],
    *,
    episodes: int | None = None,
    steps: int | None = None,
) -> dict[str, Any]:
    from teamdfa.envs.render import save_episode
    from teamdfa.policies.evaluate import plot_team_trajectory
    from teamdfa.policies.rollout import rollout_command

    episodes = run.episodes if episodes is None else episodes
    steps = run.steps if steps is None else steps
    # The policy's own embedder (the one it was trained with), whatever --embedder says:
    # a 64-dim hashing vector cannot drive a policy trained on 384-dim MiniLM commands.
    stats = rollout_command(
        run.command,
        str(policy),
        n_episodes=episodes,
        max_steps=steps,
        seed=0,
        safety=True,
        env_overrides=dict(run.env_overrides),
        record=True,
    )
    save_episode(stats.frames[::2], folder / "episode.gif", fps=15)
    plot_team_trajectory(stats, folder / "trajectory.png", title=run.command)
    result = {
        "command": run.command,
        "scenario": run.scenario,
        "episodes": episodes,
        "max_steps": steps,
        "settings": dict(run.env_overrides),
        "note": run.note,
        "success_rate": stats.success_rate,
        "success": stats.success.tolist(),
        "steps": stats.steps.tolist(),
        "contacts_per_1000": stats.contacts_per_1000,
        "events_episode0": [[k, e] for k, e in stats.event_log],
        "subtasks_robot0": [list(change) for change in stats.subtask_changes()],
        "filter_ms_per_step": 1000 * stats.filter_s / max(int(stats.steps.max()), 1),
    }
    (folder / "team.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def _model_embedder(model: Path, default: str) -> str:
    """The ``--embedder`` choice a distiller was trained with (its ORIGIN.json), else
    ``default``."""
    try:
        name = str(json.loads((model / "ORIGIN.json").read_text()).get("embedder") or "")
    except (OSError, ValueError):
        return default
    if "MiniLM" in name:
        return "minilm"
    return "hashing" if name.startswith("hashing") else default


def _shipped_policy(name: str = "retrieve-flag") -> Path | None:
    return _packaged("teamdfa.policies", name, "policy.safetensors")


def _shipped_distiller(name: str = "distiller") -> Path | None:
    return _packaged("teamdfa.extract", name, "weights.safetensors")


def _packaged(package: str, name: str, marker: str) -> Path | None:
    """The folder ``pretrained/<name>`` of an installed package, if it holds ``marker``."""
    from importlib.resources import files

    try:
        path = Path(str(files(package) / "pretrained" / name))
    except ModuleNotFoundError:
        return None
    return path if (path / marker).exists() else None


def _tree(path: Path) -> str:
    from .pipeline import tree_digest

    return tree_digest(path)


def _write_report(root: Path, summary: dict[str, Any]) -> dict[str, Any]:
    lines = ["# teamdfa demo report", ""]
    library = summary.get("library", {})
    lines += [
        f"Task library {library.get('version')}: {library.get('tasks')} tasks "
        f"({', '.join(f'{k}: {v}' for k, v in library.get('families', {}).items())}); "
        "specs in `library/specs/`.",
        "",
    ]
    distill = summary.get("distill", {})
    if distill:
        evaluation, train = distill.get("eval", {}), distill.get("train", {})
        splits = evaluation.get("splits", {})
        lines += [
            "## Fresh distiller",
            "",
            f"{evaluation.get('parameters')} parameters, {train.get('steps')} steps in "
            f"{train.get('wall_s', 0):.0f} s (full metrics: `distill/metrics.json`).",
            "",
            "| split | step accuracy | sequence accuracy |",
            "|---|---|---|",
            *(
                f"| {name} | {split.get('step_acc', 0):.4f} | {split.get('seq_acc', 0):.4f} |"
                for name, split in splits.items()
            ),
            "",
            "![rollouts](distill/rollouts.png)",
            "",
        ]
    for name, verdict in summary.get("verify", {}).items():
        lines += [
            f"## Verification of the {name} GRU",
            "",
            f"{verdict.get('verified')} of {verdict.get('tasks')} tasks verified; "
            f"full table: [verify-{name}/report.md](verify-{name}/report.md).",
            "",
        ]
        if verdict.get("failed"):
            lines += ["Not verified: " + ", ".join(map(str, verdict["failed"])), ""]
    certify = summary.get("certify")
    if certify:
        lines += [
            "## Certificates of the ternary GRU (every word length)",
            "",
            f"The shipped `distiller-ternary` (state rounded to {{-1, 0, 1}} each step): "
            f"{certify['certified']} of {certify['tasks']} tasks certified, i.e. its "
            f"sub-task trace equals the spec's on every event word of any length "
            f"({certify['verified']} of the {certify['tasks']} verify by extraction); "
            f"certificates in "
            f"`certify-ternary/certificates/` (re-check: `teamdfa check-certificate "
            f"CERT extract/pretrained/distiller-ternary`).",
            "",
            *(f"- not certified: {task}: {why}" for task, why in certify["failures"].items()),
            "",
        ]
    stages = {run.scenario: run.stage for run in TEAMS}
    for scenario, team in summary.get("teams", {}).items():
        stage = stages.get(scenario, "team")
        note = f" ({team['note']})" if team.get("note") else ""
        lines += [
            f"## Team rollout: {scenario} (shipped policy, safety filter on)",
            "",
            f'Command: "{team["command"]}"{note}: '
            f"success {team['success_rate']:.0%} of {team['episodes']} episodes within "
            f"{team['max_steps']} steps, {team['contacts_per_1000']:.2f} robot-robot contacts "
            f"per 1,000 robot-steps, safety filter {team['filter_ms_per_step']:.2f} ms per "
            f"step (all copies). Details: `{stage}/team.json`.",
            "",
            f"![trajectory]({stage}/trajectory.png)",
            "",
            f"![episode]({stage}/episode.gif)",
            "",
        ]
    (root / "README.md").write_text("\n".join(lines))
    return {"report": str(root / "README.md")}


def _human(summary: dict[str, Any]) -> str:
    lines = [f"demo report: {summary['output']}/README.md"]
    for name, verdict in summary.get("verify", {}).items():
        lines.append(f"  {name} GRU: {verdict.get('verified')}/{verdict.get('tasks')} verified")
    certify = summary.get("certify")
    if certify:
        lines.append(f"  ternary GRU: {certify['certified']}/{certify['tasks']} certified "
                     "for every word length")  # fmt: skip
    for scenario, team in summary.get("teams", {}).items():
        lines.append(
            f"  team ({scenario}, filter on): {team['success_rate']:.0%} success, "
            f"{team['contacts_per_1000']:.2f} contacts/1000 robot-steps"
        )
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(EXIT_BAD_INPUT)
