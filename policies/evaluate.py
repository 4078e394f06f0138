"""Evaluation harness: the paper's tables for a trained policy checkpoint.

:func:`evaluate_tasks` runs closed-loop episodes (policy + per-robot GRU copies + QP
safety filter, :func:`teamdfa.policies.rollout.run_team`) for a list of library tasks
and returns one :class:`EvalRow` per task; the family reports build on it:

* ``retrieve_flag`` (:func:`retrieve_flag_report`): success per task, held-out
  paraphrases, 20% event drop, ``Flag lost`` disruptions (recovery rate: success among
  episodes in which a carried flag was lost), scaling to 6/9/12 robots (success and
  amortized per-robot inference time), contacts per 1,000 robot-steps with and without
  the filter;
* ``search_rescue`` (:func:`search_rescue_report`): paper Table I (success at 800 and
  250 steps per DFA family) and Table II (held-out paraphrases, 20% event drop), plus the
  budget's ceiling: :class:`OracleRescue`, a scripted team on the true state
  (:func:`oracle_rows`);
* ``multi_room`` (:func:`multi_room_report`): success in each of the six initial
  configurations.

:func:`write_report` writes ``<name>.md`` and ``<name>.json``; :func:`plot_learning_curves`
turns ``scalars.csv`` files into a PNG; :func:`write_comparison` and :func:`plot_comparison`
put the reports of several checkpoints (the paper's methods) side by side.

Examples:
    >>> row = EvalRow(task="t", split="train", n_robots=3, max_steps=10, episodes=2,
    ...               success=0.5, mean_steps=7.0, contacts_per_1000=0.0, recovery=None,
    ...               inference_ms_per_robot=0.01, safety=True, event_drop=0.0)
    >>> print(markdown_table([row], ["task", "success"]))
    | task | success |
    |---|---|
    | t | 50.0% |
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from teamdfa.automata.library import SAR_FAMILIES, load_library

from .rollout import (
    deployment_overrides,
    run_team,
    safety_config_for,
    task_env_overrides,
    team_spec,
)

__all__ = [
    "ORACLE_PLANS",
    "EvalRow",
    "OracleRescue",
    "evaluate_tasks",
    "markdown_table",
    "multi_room_report",
    "oracle_rows",
    "plot_comparison",
    "plot_learning_curves",
    "retrieve_flag_report",
    "search_rescue_report",
    "write_comparison",
    "write_report",
]

MULTI_ROOM_STARTS = ("room1", "room2", "room3", "room4", "random", "even")


@dataclass
class EvalRow:
    """Success and costs of one task under one setting."""

    task: str
    """Library task id (or a setting label)."""
    split: str
    """Command split: ``"train"`` or ``"held_out"``."""
    n_robots: int
    """Team size."""
    max_steps: int
    """Step budget per episode."""
    episodes: int
    """Episodes run."""
    success: float
    """Fraction of successful episodes."""
    mean_steps: float
    """Mean steps to success over successful episodes (nan when none)."""
    contacts_per_1000: float
    """Robot-robot contacts per 1,000 robot-steps."""
    recovery: float | None
    """Success among episodes with a ``Flag lost`` disruption (None when none happened)."""
    inference_ms_per_robot: float
    """GRU + policy inference per robot per control loop, amortized over the batch (ms)."""
    safety: bool
    """Whether the QP safety filter was on."""
    event_drop: float
    """Probability of dropping each event bit the GRU copies saw."""
    setting: str = ""
    """Free label (initial configuration, family, ...)."""
    violated: float | None = None
    """Fraction of episodes whose team events broke the task automaton (a dead state:
    search-and-rescue's ordering constraints); None where no team-level spec applies."""
    aggregate: str = "or"
    """How the GRU copies shared events (``MAPPOConfig.aggregate``: or, relay, ...)."""
    shield: bool = False
    """Whether each robot's copy of the task automaton kept it out of the regions where it
    could fire a fatal event (:class:`teamdfa.policies.rollout.TaskShield`)."""
    event_trigger: str = "edge"
    """When the scenario's events fired (``ArenaConfig.event_trigger``): ``"edge"``, once as
    a condition begins; ``"level"``, every step it holds (a dropped event fires again)."""
    safety_mode: str = "centralized"
    """How the filter was solved (``SafetyConfig.mode``): one QP for the team
    (``"centralized"``) or one per robot with its neighbours (``"decentralized"``)."""


def evaluate_tasks(
    loaded,
    task_ids: Sequence[str],
    *,
    episodes: int = 20,
    max_steps: int = 400,
    n_robots: int | None = None,
    split: str = "train",
    event_drop: float = 0.0,
    safety: bool = True,
    env_overrides: dict | None = None,
    seed: int = 0,
    setting: str = "",
    shield: bool = False,
    safety_mode: str = "centralized",
    progress: Callable[[], None] | None = None,
) -> list[EvalRow]:
    """One :class:`EvalRow` per task: ``episodes`` episodes of the loaded checkpoint.

    Each episode draws a command of ``split`` for its task (multi-room: each robot the
    command of the room it starts in); the canonical command for a compiled GRU, which is
    exact on the canonical embeddings only. ``shield``: the :class:`TaskShield` too, where
    the filter is on and the task has a team automaton (the row's ``shield`` says).
    ``progress()`` is called after each row.
    """
    cfg = loaded.config
    library = load_library()
    embedder = loaded.embedder()
    rng = np.random.default_rng(seed)
    rows = []
    for task_id in task_ids:
        task = library[task_id]
        env = _task_env(cfg, task, episodes, max_steps, n_robots, env_overrides, seed)
        texts = _commands(loaded, task, split)
        per_robot = _robot_tasks(env, task_id, library)
        vectors = {}
        embeddings = np.zeros((episodes, env.n_agents, 0), dtype=np.float32)
        rows_needed = sorted({t for row in per_robot for t in row})
        for t in rows_needed:
            options = _commands(loaded, library[t], split) if t != task_id else texts
            vectors[t] = np.asarray(embedder.embed(list(options)), dtype=np.float32)
        dim = next(iter(vectors.values())).shape[-1]
        embeddings = np.zeros((episodes, env.n_agents, dim), dtype=np.float32)
        for b in range(episodes):
            for r in range(env.n_agents):
                table = vectors[per_robot[b][r]]
                embeddings[b, r] = table[rng.integers(len(table))]
        reasoner = loaded.reasoner(env.event_names, event_drop=event_drop, seed=seed)
        safety_config = safety_config_for(env, mode=safety_mode) if safety else None
        spec = team_spec(task, cfg.scenario)
        shielded = shield and safety and spec is not None
        stats = run_team(
            loaded.policy,
            reasoner,
            env,
            embeddings,
            max_steps=max_steps,
            seed=seed,
            conditioning=cfg.conditioning_input,
            safety=safety_config,
            spec=spec,
            shield=shielded,
        )
        recovery = None
        if "Flag lost" in env.event_names and stats.event_counts is not None:
            lost = stats.event_counts[:, env.event_names.index("Flag lost")] > 0
            if lost.any():
                recovery = float(stats.success[lost].mean())
        steps_run = max(int(stats.steps.max()), 1)
        rows.append(
            _row(
                stats,
                env,
                task=task_id,
                split=split,
                max_steps=max_steps,
                episodes=episodes,
                recovery=recovery,
                inference_ms_per_robot=1e3
                * stats.inference_s
                / (steps_run * episodes * env.n_agents),
                safety=safety,
                event_drop=event_drop,
                setting=setting,
                aggregate=cfg.aggregate,
                shield=shielded,
                safety_mode=safety_mode,
            )
        )
        if progress is not None:
            progress()
    return rows


def _row(stats, env, **fields) -> EvalRow:
    """An :class:`EvalRow` of ``fields`` plus what :func:`run_team`'s ``stats`` measured."""
    return EvalRow(
        n_robots=env.n_agents,
        success=stats.success_rate,
        mean_steps=float(stats.steps[stats.success].mean())
        if stats.success.any()
        else float("nan"),
        contacts_per_1000=stats.contacts_per_1000,
        violated=None if stats.violated is None else float(stats.violated.mean()),
        event_trigger=env.config.event_trigger,
        **fields,
    )


def _task_env(cfg, task, episodes, max_steps, n_robots=None, env_overrides=None, seed=0):
    """The batched scenario a task is evaluated in (``episodes`` copies, reset at ``seed``):
    the checkpoint's settings but its training-only augmentations (``training_only`` of
    the scenario's config), then the task's, then ``env_overrides``."""
    from teamdfa.envs import make_batched

    overrides = deployment_overrides(cfg)
    overrides.update(task_env_overrides(task))
    overrides.update(env_overrides or {})
    if n_robots is not None:
        overrides["n_robots"] = n_robots
    overrides["max_steps"] = max_steps
    env = make_batched(cfg.scenario, n_envs=episodes, seed=seed, **overrides)
    env.reset(seed=seed)
    return env


#: The scripted oracle's plan per search-and-rescue family: rescue order (None: the
#: shortest carry route, per episode), and whether the scouts search for the targets in
#: parallel (``mutex`` forbids searching for target 2 before target 1 is rescued, so its
#: scouts search together).
ORACLE_PLANS: dict[str, tuple[tuple[int, ...] | None, bool]] = {
    "sar/either": (None, True),
    "sar/1-first": ((0, 1), True),
    "sar/2-first": ((1, 0), True),
    "sar/mutex": ((0, 1), False),
}


class OracleRescue:
    """A scripted search-and-rescue team that reads the true state, hidden targets
    included: the scenario's reference ceiling for a step budget, not a method.

    Scouts head straight for the true position of a pending target (each its own with
    ``parallel_scouts``) until it is found, then hold; without ``parallel_scouts`` they
    all search for the current one, from its far side and steering clear of the next
    one's sensing disc (``mutex``: finding target 2 first breaks the task). The
    carriers flank the current target (``order``) on the side away from the next one (a
    carrier grasps its *nearest* found target: flanking two adjacent targets from between
    them splits the carriers between them), lift it together and drive it to its bay.
    Actions are proportional steering (``gain``), clipped to the unit box.

    Args:
        env: the batched search-and-rescue scenario it drives (read every step), reset
            for the episodes this oracle runs (one oracle per batch of episodes).
        order: rescue order of the target indices; None: per episode, the order whose
            carry route (carriers' centre to the first target, each target to its bay,
            each bay to the next target) is shortest, fixed at the first step.
        parallel_scouts: scouts search for different pending targets at once.
    """

    def __init__(
        self, env, order=(0, 1), *, parallel_scouts: bool = True, gain: float = 4.0
    ) -> None:
        self.env, self.parallel_scouts, self.gain = env, parallel_scouts, gain
        self.order = None if order is None else tuple(order)
        self._orders: list[tuple[int, ...]] | None = None

    def _route_orders(self) -> list[tuple[int, ...]]:
        env = self.env
        carriers = ~np.asarray(env.is_scout)
        orders = []
        for b in range(env.n_envs):
            start = env.pos[b, carriers].mean(axis=0)

            def length(order, b=b, start=start):
                points = [start]
                for t in order:
                    points += [env.target_pos[b, t], env.bay_pos[b, t]]
                return sum(np.linalg.norm(q - p) for p, q in itertools.pairwise(points))

            targets = range(env.target_pos.shape[1])
            orders.append(min(itertools.permutations(targets), key=length))
        return orders

    def act(self, obs, cond, adjacency, deterministic: bool = True):
        """``(n_envs, n_agents, 2)`` actions, as a policy's (the inputs are ignored)."""
        import torch

        env = self.env
        sensing = env.config.sensing_radius
        actions = np.zeros((env.n_envs, env.n_agents, 2))
        scouts = np.flatnonzero(env.is_scout)
        carriers = np.flatnonzero(~np.asarray(env.is_scout))
        if self._orders is None:
            self._orders = self._route_orders() if self.order is None else [self.order] * env.n_envs
        for b in range(env.n_envs):
            pending = [t for t in self._orders[b] if not env.rescued[b, t]]
            if not pending:
                continue
            current = pending[0]
            target = env.target_pos[b, current]
            away = np.array([0.0, 1.0])
            if len(pending) > 1:  # approach and grasp from the side away from the next target
                gap = target - env.target_pos[b, pending[1]]
                if np.linalg.norm(gap) > 1e-6:
                    away = gap / np.linalg.norm(gap)
            for k, i in enumerate(scouts):
                t = pending[k % len(pending)] if self.parallel_scouts else current
                if env.found[b, t]:
                    continue  # hold
                if self.parallel_scouts or len(pending) == 1:
                    actions[b, i] = env.target_pos[b, t] - env.pos[b, i]
                    continue
                # Searching for one target only (mutex): stay out of the next one's sensing
                # disc, and come at the current one from its far side.
                toward = target + 0.5 * sensing * away - env.pos[b, i]
                actions[b, i] = toward / max(np.linalg.norm(toward), 0.25)
                other = env.pos[b, i] - env.target_pos[b, pending[1]]
                gap = np.linalg.norm(other)
                if gap < sensing + 0.3:  # pushed out harder than pulled in
                    actions[b, i] += 3.0 * other / max(gap, 1e-6)
            across = np.array([-away[1], away[0]])
            for k, i in enumerate(carriers):
                if env.lifted[b, current]:
                    actions[b, i] = env.bay_pos[b, current] - target
                else:
                    side = 0.12 * (1.0 if k % 2 == 0 else -1.0)
                    actions[b, i] = target + 0.1 * away + side * across - env.pos[b, i]
        return torch.as_tensor(np.clip(self.gain * actions, -1.0, 1.0), dtype=torch.float32)


def oracle_rows(
    loaded,
    task_ids: Sequence[str],
    *,
    episodes: int = 20,
    max_steps: int = 800,
    seed: int = 0,
    safety_mode: str = "centralized",
    progress: Callable[[], None] | None = None,
) -> list[EvalRow]:
    """:class:`OracleRescue` in the episodes :func:`evaluate_tasks` runs (same scenario
    settings and seeds, safety filter on): one row per search-and-rescue family, setting
    ``"oracle"``. Success of a team that knows where the hidden targets are bounds what a
    budget allows in this scenario's geometry. ``progress()`` is called after each row."""
    cfg = loaded.config
    library = load_library()
    rows = []
    for task_id in task_ids:
        task = library[task_id]
        order, parallel = ORACLE_PLANS[task_id]
        env = _task_env(cfg, task, episodes, max_steps, seed=seed)
        stats = run_team(
            OracleRescue(env, order, parallel_scouts=parallel),
            None,
            env,
            np.zeros((episodes, env.n_agents, 1), dtype=np.float32),
            max_steps=max_steps,
            seed=seed,
            conditioning="none",
            safety=safety_config_for(env, mode=safety_mode),
            spec=team_spec(task, cfg.scenario),
        )
        rows.append(
            _row(
                stats,
                env,
                task=task_id,
                split="-",
                max_steps=max_steps,
                episodes=episodes,
                recovery=None,
                inference_ms_per_robot=0.0,
                safety=True,
                event_drop=0.0,
                setting="oracle",
                aggregate="true state",
                safety_mode=safety_mode,
            )
        )
        if progress is not None:
            progress()
    return rows


def _commands(loaded, task, split: str) -> tuple[str, ...]:
    if loaded.config.distiller is None:  # compiled GRU: exact on the canonical command only
        return (task.command,)
    return task.texts(split)


def _robot_tasks(env, task_id: str, library) -> list[list[str]]:
    """Task id per episode and robot (multi-room: the task of the robot's start room)."""
    B, N = env.n_envs, env.n_agents
    if getattr(env, "name", "") != "multi_room":
        return [[task_id] * N for _ in range(B)]
    width = env.config.room_width
    rooms = np.clip((env.pos[..., 0] // width).astype(int) + 1, 1, env.config.n_rooms)
    names = {
        1: "multi-room",
        2: "multi-room/from-room-2",
        3: "multi-room/from-room-3",
        4: "multi-room/from-room-4",
    }
    return [[names[int(rooms[b, r])] for r in range(N)] for b in range(B)]


# ------------------------------------------------------------------ family reports
#: Progress of a report: ``progress(rows done, rows in all)`` after each row.
Progress = Callable[[int, int], None]

#: One part of a report section: the row function, its task ids, its keyword arguments.
_Part = tuple[Callable[..., list[EvalRow]], Sequence[str], dict]


def _run_report(
    loaded, sections: dict[str, list[_Part]], progress: Progress | None
) -> dict[str, list[EvalRow]]:
    """Run every part of every section in order (one row per task id), reporting progress."""
    total = sum(len(tasks) for parts in sections.values() for _, tasks, _ in parts)
    done = 0

    def tick() -> None:
        nonlocal done
        done += 1
        progress(done, total)

    report = {}
    for name, parts in sections.items():
        rows: list[EvalRow] = []
        for rows_of, tasks, kwargs in parts:
            rows += rows_of(loaded, tasks, **kwargs, progress=None if progress is None else tick)
        report[name] = rows
    return report


def retrieve_flag_report(
    loaded,
    *,
    episodes: int = 20,
    seed: int = 0,
    shield: bool = False,
    safety_mode: str = "centralized",
    progress: Progress | None = None,
) -> dict[str, list[EvalRow]]:
    """Retrieve-the-flag tables (see the module docstring)."""
    tasks = list(loaded.task_ids)
    common = {"episodes": episodes, "seed": seed, "shield": shield, "safety_mode": safety_mode}
    lost = {"env_overrides": {"flag_lost_prob": 0.02}, "setting": "flag_lost_prob=0.02"}
    sections = {
        "success": [(evaluate_tasks, tasks, common)],
        "event_drop": [(evaluate_tasks, tasks, common | {"event_drop": 0.2})],
        "flag_lost": [(evaluate_tasks, tasks, common | lost)],
        "no_filter": [(evaluate_tasks, tasks, common | {"safety": False})],
    }
    if loaded.config.distiller is not None:  # a compiled GRU knows the canonical commands only
        sections["held_out"] = [(evaluate_tasks, tasks, common | {"split": "held_out"})]
    sections["scaling"] = [
        (evaluate_tasks, tasks[:1], common | {"n_robots": n, "setting": f"N={n}"})
        for n in (3, 6, 9, 12)
    ]
    return _run_report(loaded, sections, progress)


def search_rescue_report(
    loaded,
    *,
    episodes: int = 20,
    seed: int = 0,
    shield: bool = False,
    safety_mode: str = "centralized",
    progress: Progress | None = None,
) -> dict[str, list[EvalRow]]:
    """Paper Tables I and II for the search-and-rescue families."""
    families = [f"sar/{f}" for f in SAR_FAMILIES]
    common = {"episodes": episodes, "seed": seed, "shield": shield, "safety_mode": safety_mode}
    short = common | {"max_steps": 250}
    oracle = {"episodes": episodes, "seed": seed, "safety_mode": safety_mode}
    sections = {
        "table1_800": [(evaluate_tasks, families, common | {"max_steps": 800})],
        "table1_250": [(evaluate_tasks, families, short)],
        "table2_held_out": [(evaluate_tasks, families, short | {"split": "held_out"})],
        "table2_event_drop": [(evaluate_tasks, families, short | {"event_drop": 0.2})],
        # The ceiling of each budget in this geometry: a scripted team on the true state.
        "oracle": [
            (oracle_rows, families, {**oracle, "max_steps": budget}) for budget in (800, 250)
        ],
    }
    return _run_report(loaded, sections, progress)


def multi_room_report(
    loaded,
    *,
    episodes: int = 500,
    seed: int = 0,
    shield: bool = False,
    safety_mode: str = "centralized",
    progress: Progress | None = None,
) -> dict[str, list[EvalRow]]:
    """Success in each of the six initial configurations of the multi-room scenario."""
    common = {"episodes": episodes, "seed": seed, "shield": shield, "safety_mode": safety_mode}
    parts = [
        (evaluate_tasks, ["multi-room"], common | {"env_overrides": {"start": s}, "setting": s})
        for s in MULTI_ROOM_STARTS
    ]
    return _run_report(loaded, {"configurations": parts}, progress)


REPORTS = {
    "retrieve_flag": retrieve_flag_report,
    "search_rescue": search_rescue_report,
    "multi_room": multi_room_report,
}


# -------------------------------------------------------------------------- output
def markdown_table(rows: Sequence[EvalRow], columns: Sequence[str]) -> str:
    """A Markdown table of ``rows`` (fractions as percentages)."""
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        cells = []
        for column in columns:
            value = getattr(row, column)
            if column in ("success", "violated", "recovery") and value is not None:
                cells.append(f"{100 * value:.1f}%")
            elif isinstance(value, float):
                cells.append(f"{value:.4g}")
            else:
                cells.append(str(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(
    report: dict[str, list[EvalRow]],
    directory: str | Path,
    name: str,
    run: dict | None = None,
) -> Path:
    """Write ``<name>.md`` and ``<name>.json`` into ``directory``; returns the Markdown path.

    ``run``: what the rows were measured with (checkpoint, seed, aggregation, the scenario
    settings over the defaults, ...), JSON-serialisable: a line under the Markdown title
    and the JSON's ``"run"`` entry (beside one list of rows per section).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    columns = [
        "task",
        "setting",
        "split",
        "n_robots",
        "max_steps",
        "episodes",
        "success",
        "violated",
        "recovery",
        "mean_steps",
        "contacts_per_1000",
        "inference_ms_per_robot",
        "safety",
        "safety_mode",
        "shield",
        "event_drop",
        "event_trigger",
    ]
    parts = [f"# {name}\n"]
    if run:
        parts += ["; ".join(f"{key}: {_setting_text(value)}" for key, value in run.items()), ""]
    for section, rows in report.items():
        parts += [f"## {section}\n", markdown_table(rows, columns), ""]
    markdown = directory / f"{name}.md"
    markdown.write_text("\n".join(parts))
    data: dict = {k: [dataclasses.asdict(r) for r in rows] for k, rows in report.items()}
    if run:
        data["run"] = run
    (directory / f"{name}.json").write_text(json.dumps(data, indent=2))
    return markdown


def _setting_text(value: object) -> str:
    """``{"a": 1}`` -> ``a=1``, other values as they print."""
    if isinstance(value, dict):
        return " ".join(f"{k}={v}" for k, v in value.items()) or "(none)"
    return str(value)


def _comparison_rows(reports: dict[str, dict[str, list[EvalRow]]]):
    """``[(section, row label, {method: success})]`` over the sections and rows that
    every report has (rows keyed by task, setting, split, robots and budget)."""

    def key(row: EvalRow) -> tuple:
        return (row.task, row.setting, row.split, row.n_robots, row.max_steps, row.event_drop)

    first = next(iter(reports.values()))
    out = []
    for section, rows in first.items():
        by_method = {
            m: {key(r): r.success for r in report.get(section, [])} for m, report in reports.items()
        }
        for row in rows:
            k = key(row)
            if all(k in found for found in by_method.values()):
                label = " ".join(str(x) for x in (row.task, row.setting) if x)
                out.append((section, label, {m: found[k] for m, found in by_method.items()}))
    return out


def write_comparison(
    reports: dict[str, dict[str, list[EvalRow]]], directory: str | Path, name: str
) -> Path:
    """Success of several checkpoints' reports (``{method: report}``, same scenario) side by
    side: ``<name>.md`` (one column per method) and ``<name>.json``; returns the Markdown."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    methods = list(reports)
    lines = [f"# {name}\n", "| section | row | " + " | ".join(methods) + " |"]
    lines.append("|---|---|" + "---|" * len(methods))
    data = []
    for section, label, success in _comparison_rows(reports):
        cells = " | ".join(f"{100 * success[m]:.1f}%" for m in methods)
        lines.append(f"| {section} | {label} | {cells} |")
        data.append({"section": section, "row": label, "success": success})
    markdown = directory / f"{name}.md"
    markdown.write_text("\n".join(lines) + "\n")
    (directory / f"{name}.json").write_text(json.dumps(data, indent=2))
    return markdown


def _save(figure, path: str | Path, **options) -> Path:
    """Write a matplotlib figure to ``path`` (folders made), close it, return the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, **{"dpi": 120, **options})
    plt.close(figure)
    return path


def plot_comparison(
    reports: dict[str, dict[str, list[EvalRow]]], path: str | Path, title: str = ""
) -> Path:
    """Grouped bars of success per row (x) and method (colour), as the paper's Fig. 4
    (right); writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _comparison_rows(reports)
    methods = list(reports)
    width = 0.8 / max(len(methods), 1)
    figure, axis = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) + 2), 4))
    x = np.arange(len(rows))
    for i, method in enumerate(methods):
        values = [100 * success[method] for _, _, success in rows]
        axis.bar(x + (i - (len(methods) - 1) / 2) * width, values, width, label=method)
    axis.set_xticks(x, [label for _, label, _ in rows], rotation=30, ha="right")
    axis.set_ylabel("success (%)")
    axis.set_ylim(0, 119)  # room above the bars for the legend
    axis.set_title(title)
    axis.legend(loc="upper center", ncol=len(methods))
    axis.grid(alpha=0.3, axis="y")
    figure.tight_layout()
    return _save(figure, path)


def plot_learning_curves(
    runs: dict[str, str | Path], path: str | Path, metric: str = "success_rate"
) -> Path:
    """Plot ``metric`` against frames for every ``{label: run folder}`` into a PNG."""
    import csv

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for label, folder in runs.items():
        with (Path(folder) / "scalars.csv").open() as handle:
            rows = list(csv.DictReader(handle))
        frames = [float(r["frames"]) for r in rows]
        values = [float(r[metric]) for r in rows]
        axis.plot(frames, values, label=label)
    axis.set_xlabel("team frames")
    axis.set_ylabel(metric)
    axis.legend()
    axis.grid(alpha=0.3)
    figure.tight_layout()
    return _save(figure, path)


def plot_team_trajectory(stats, path: str | Path, *, title: str = "") -> Path:
    """Robot paths of copy 0 of a recorded rollout (``run_team(..., record=True)``) over
    its last frame, with the events that fired along the way; writes a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if stats.trajectory is None or not stats.frames:
        raise ValueError("plot_team_trajectory needs a rollout run with record=True")
    width, height = stats.arena
    figure, axes = plt.subplots(figsize=(6, 6 * height / width + 0.6))
    axes.imshow(stats.frames[-1], extent=(0, width, 0, height), origin="upper", alpha=0.55)
    for robot in range(stats.trajectory.shape[1]):
        path_xy = stats.trajectory[:, robot]
        axes.plot(path_xy[:, 0], path_xy[:, 1], lw=1.5, label=f"robot {robot}")
        axes.plot(*path_xy[0], "o", color="k", ms=4)
    for step, event in stats.event_log[:12]:
        x, y = stats.trajectory[min(step, len(stats.trajectory) - 1)].mean(axis=0)
        axes.annotate(f"{step}: {event}", (x, y), fontsize=7, alpha=0.8)
    axes.set_xlim(0, width)
    axes.set_ylim(0, height)
    axes.set_aspect("equal")
    axes.legend(fontsize=7, loc="upper right")
    outcome = "success" if bool(stats.success[0]) else "not done"
    axes.set_title(f"{title} ({outcome} in {int(stats.steps[0])} steps)", fontsize=9)
    return _save(figure, path, dpi=110, bbox_inches="tight")
