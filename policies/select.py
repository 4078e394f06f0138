"""Best of several training seeds: train them side by side, keep the one that validates best.

From scratch, the training seed decides more than the frames do: three 1e6-frame
multi-room runs of the same command reached 100/100/100/100/98/95%, 100/100/99/99/100/99%
and 97/100/97/5/94/89% in the six start configurations. With two cores, two seeds train in
the wall time of one (each run uses one core), so :func:`train_seeds` trains one
candidate per seed in its own process, runs each candidate's validation episodes there
(a seed of their own, :data:`VALIDATION_SEED`, so the evaluation seeds a user reports on
play no part in the choice), and copies the winner to the output folder, which then
loads like any checkpoint (``teamdfa eval OUT``). Every candidate stays in
``OUT/seed-S``; ``OUT/selection.json`` lists them with their validation rows.

The choice: the highest mean success over the validation rows, then the highest worst
row, then the lower seed. Validation rows per scenario (:func:`validation_rows`):
multi-room's six start configurations, retrieve-the-flag's tasks, search-and-rescue's
four families at 800 and at 250 steps; safety filter on, task shield on request.

Re-running the same call resumes each candidate from its folder (a finished one trains
no further) and validates again; a candidate that fails is reported with its error, the
others are kept.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from .mappo import MAPPOConfig, TrainError

__all__ = [
    "VALIDATION_SEED",
    "Candidate",
    "Selection",
    "choose",
    "train_seeds",
    "validation_rows",
]

#: Seed of the validation episodes (apart from the usual evaluation seeds 0, 1, ...).
VALIDATION_SEED = 10_007
#: Files of a checkpoint folder copied to the output (``resume/`` stays with the candidate).
_CHECKPOINT_FILES = ("config.json", "policy.safetensors", "scalars.csv", "scalars.jsonl")


@dataclass
class Candidate:
    """One training seed's run and its validation."""

    seed: int
    folder: str
    frames: int = 0
    wall_s: float = 0.0
    success: float = float("nan")
    """Mean validation success over the rows."""
    worst: float = float("nan")
    """The lowest row's success."""
    rows: list[dict] = field(default_factory=list)
    """``{"task", "setting", "max_steps", "episodes", "success"}`` per validation row."""
    error: str | None = None
    """Why the run failed (its other fields are then empty)."""

    @property
    def key(self) -> tuple[float, float, int]:
        """The ordering of :func:`choose` (larger is better)."""
        return (self.success, self.worst, -self.seed)


@dataclass
class Selection:
    """What :func:`train_seeds` returns (and writes to ``OUT/selection.json``)."""

    output: str
    chosen: Candidate
    candidates: list[Candidate]
    episodes: int
    validation_seed: int
    wall_s: float
    shield: bool = False

    def to_dict(self) -> dict:
        return {
            "output": self.output,
            "chosen_seed": self.chosen.seed,
            "episodes": self.episodes,
            "validation_seed": self.validation_seed,
            "shield": self.shield,
            "wall_s": self.wall_s,
            "rule": "highest mean validation success, then highest worst row, then lower seed",
            "candidates": [dataclasses.asdict(c) for c in self.candidates],
        }


def choose(candidates: Sequence[Candidate]) -> Candidate:
    """The best candidate that ran (:attr:`Candidate.key`); :class:`TrainError` if none did."""
    ran = [c for c in candidates if c.error is None]
    if not ran:
        errors = "; ".join(f"seed {c.seed}: {c.error}" for c in candidates)
        raise TrainError(f"every training seed failed ({errors})")
    return max(ran, key=lambda c: c.key)


def validation_rows(
    loaded, *, episodes: int, seed: int = VALIDATION_SEED, shield: bool = False
) -> list:
    """The :class:`~teamdfa.policies.evaluate.EvalRow` s a candidate is judged on
    (``shield``: behind the task shield, as ``teamdfa eval --shield``)."""
    from teamdfa.automata.library import SAR_FAMILIES

    from .evaluate import evaluate_tasks, multi_room_report

    scenario = loaded.config.scenario
    if scenario == "multi_room":
        report = multi_room_report(loaded, episodes=episodes, seed=seed, shield=shield)
        return report["configurations"]
    if scenario == "search_rescue":
        families = [f"sar/{f}" for f in SAR_FAMILIES]
        return [
            row
            for budget in (800, 250)
            for row in evaluate_tasks(
                loaded, families, episodes=episodes, max_steps=budget, seed=seed, shield=shield
            )
        ]
    return evaluate_tasks(
        loaded, list(loaded.task_ids), episodes=episodes, seed=seed, shield=shield
    )


def train_seeds(
    cfg: MAPPOConfig,
    seeds: Sequence[int],
    output: str | Path,
    *,
    episodes: int = 10,
    validation_seed: int = VALIDATION_SEED,
    workers: int | None = None,
    shield: bool = False,
    progress: bool = True,
    on_candidate: Callable[[Candidate], None] | None = None,
) -> Selection:
    """Train ``cfg`` once per seed (``cfg.seed`` and ``cfg.log_dir`` are replaced), in
    ``workers`` processes of ``cfg.threads`` threads (default: one per seed, at most one
    per core; 0: in this process, one after another), validate each over ``episodes``
    episodes per row (``shield``: behind the task shield) and copy the best to
    ``output``. ``on_candidate`` is called as each candidate finishes. Raises
    :class:`TrainError` when every candidate failed.
    """
    seeds = [int(s) for s in seeds]
    if not seeds or len(set(seeds)) != len(seeds):
        raise TrainError(f"seeds must be distinct and at least one, got {seeds}")
    if episodes < 1:
        raise TrainError(f"validation episodes must be >= 1, got {episodes}")
    if workers is not None and workers < 0:
        raise TrainError(f"workers must be >= 0, got {workers}")
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    configs = {
        s: dataclasses.replace(cfg, seed=s, log_dir=str(output / f"seed-{s}"), progress=False)
        for s in seeds
    }
    if workers is None:
        workers = max(1, min(len(seeds), (os.cpu_count() or 1) // max(cfg.threads, 1)))
    start = time.perf_counter()
    bar = _FramesBar(progress, configs)
    results: dict[int, Candidate] = {}

    def finished(candidate: Candidate) -> None:
        results[candidate.seed] = candidate
        bar.update()
        if on_candidate is not None:
            on_candidate(candidate)

    try:
        if workers == 0:
            for c in configs.values():
                finished(_run_candidate(c, episodes, validation_seed, shield))
        else:
            _run_in_pool(configs, (episodes, validation_seed, shield), workers, bar, finished)
    finally:
        bar.close()
    candidates = [results[s] for s in seeds]
    chosen = choose(candidates)
    _copy_checkpoint(Path(chosen.folder), output)
    selection = Selection(
        output=str(output),
        chosen=chosen,
        candidates=candidates,
        episodes=episodes,
        validation_seed=validation_seed,
        wall_s=time.perf_counter() - start,
        shield=shield,
    )
    (output / "selection.json").write_text(json.dumps(selection.to_dict(), indent=2) + "\n")
    return selection


def _run_in_pool(configs, validation, workers, bar, finished) -> None:
    """Each candidate in a spawned process (no state shared with this one); ``validation``
    is ``(episodes, seed, shield)``."""
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        pending = {pool.submit(_run_candidate, c, *validation): s for s, c in configs.items()}
        while pending:
            done, _ = wait(pending, timeout=2.0, return_when=FIRST_COMPLETED)
            bar.update()
            for future in done:
                seed = pending.pop(future)
                try:
                    candidate = future.result()
                except Exception as error:  # a crashed worker, not a TrainError
                    candidate = Candidate(
                        seed, str(configs[seed].log_dir), error=f"{type(error).__name__}: {error}"
                    )
                finished(candidate)


def _run_candidate(
    cfg: MAPPOConfig, episodes: int, validation_seed: int, shield: bool = False
) -> Candidate:
    """Train and validate one seed (in a worker process)."""
    from .mappo import load_policy, train

    candidate = Candidate(cfg.seed, str(cfg.log_dir))
    try:
        result = train(cfg)
        rows = validation_rows(
            load_policy(cfg.log_dir), episodes=episodes, seed=validation_seed, shield=shield
        )
    except (TrainError, ValueError, OSError) as error:
        candidate.error = str(error)
        return candidate
    candidate.frames = result.frames
    candidate.wall_s = result.wall_s
    candidate.rows = [
        {
            "task": r.task,
            "setting": r.setting,
            "max_steps": r.max_steps,
            "episodes": r.episodes,
            "success": r.success,
        }
        for r in rows
    ]
    successes = [r.success for r in rows]
    candidate.success = float(sum(successes) / len(successes))
    candidate.worst = float(min(successes))
    return candidate


def _copy_checkpoint(source: Path, output: Path) -> None:
    """The candidate's checkpoint files and GRU into ``output`` (replacing an older pick)."""
    for name in _CHECKPOINT_FILES:
        if (source / name).is_file():
            shutil.copy2(source / name, output / name)
    if (output / "gru").exists():
        shutil.rmtree(output / "gru")
    shutil.copytree(source / "gru", output / "gru")


class _FramesBar:
    """One rich bar over every candidate's frames, read from their ``scalars.jsonl``."""

    def __init__(self, enabled: bool, configs: dict[int, MAPPOConfig]) -> None:
        self.bar = None
        self.paths = [Path(c.log_dir) / "scalars.jsonl" for c in configs.values()]
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            total = sum(c.total_frames for c in configs.values())
            self.bar = Progress(
                TextColumn(f"MAPPO x{len(configs)} seeds"),
                BarColumn(),
                TextColumn("{task.completed:,.0f} fr"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
            )
            self.bar.start()
            self.task = self.bar.add_task("train", total=total)

    def update(self) -> None:
        if self.bar is not None:
            self.bar.update(self.task, completed=sum(_frames(p) for p in self.paths))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _frames(path: Path) -> int:
    """Frames in the last row of a ``scalars.jsonl`` (0 while there is none)."""
    try:
        lines = path.read_text().strip().splitlines()
        return int(json.loads(lines[-1])["frames"]) if lines else 0
    except (OSError, ValueError, KeyError):
        return 0
