"""Resumable pipelines: stages skipped when their inputs have not changed (content hashes).

A :class:`Pipeline` keeps ``pipeline.json`` in its folder: for every finished stage, the
hash of its inputs, the files it wrote and the summary it returned. Running a stage whose
input hash and output files are unchanged returns the recorded summary at once; anything
else runs it again. A stage is recorded only after it returns, so an interrupted run
resumes at the stage it was in. Inputs are any JSON-able values; :func:`file_digest` and
:func:`tree_digest` turn files and folders into hashes so a stage depends on content, not
on paths or times.

Examples:
    >>> import tempfile
    >>> calls = []
    >>> def build(folder):
    ...     calls.append(1)
    ...     (folder / "out.txt").write_text("42")
    ...     return {"answer": 42}
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     first = Pipeline(tmp, echo=False).run("build", {"n": 1}, build)
    ...     again = Pipeline(tmp, echo=False).run("build", {"n": 1}, build)
    ...     changed = Pipeline(tmp, echo=False).run("build", {"n": 2}, build)
    >>> first == again == changed == {"answer": 42}, len(calls)
    (True, 2)
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from teamdfa.extract.cache import file_sha256 as file_digest

__all__ = ["Pipeline", "StageRecord", "content_hash", "file_digest", "tree_digest"]

MANIFEST = "pipeline.json"


@dataclass(frozen=True)
class StageRecord:
    """What a finished stage left: its input hash, output files, summary and run time."""

    name: str
    input_hash: str
    outputs: tuple[str, ...]
    summary: dict[str, Any] = field(default_factory=dict)
    seconds: float = 0.0
    skipped: bool = False


class Pipeline:
    """Stages in one folder, each in its own sub-folder, recorded in ``pipeline.json``."""

    def __init__(self, root: str | os.PathLike, *, force: bool = False, echo: bool = True):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.force = force
        self.echo = echo
        self.records: dict[str, StageRecord] = {}
        self._manifest = self._read_manifest()

    def folder(self, name: str) -> Path:
        """The folder of stage ``name`` (created)."""
        path = self.root / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def run(
        self,
        name: str,
        inputs: Mapping[str, Any],
        stage: Callable[[Path], Mapping[str, Any] | None],
    ) -> dict[str, Any]:
        """Run ``stage(folder) -> summary`` unless a record with the same inputs exists."""
        input_hash = content_hash(inputs)
        folder = self.folder(name)
        old = self._manifest.get(name)
        if (
            not self.force
            and old is not None
            and old.input_hash == input_hash
            and all((self.root / path).exists() for path in old.outputs)
        ):
            record = StageRecord(**{**asdict(old), "skipped": True})
            self.records[name] = record
            self._say(f"[{name}] inputs unchanged, skipped (ran in {old.seconds:.1f} s)")
            return dict(old.summary)
        self._say(f"[{name}] running ...")
        start = time.perf_counter()
        summary = dict(stage(folder) or {})
        seconds = time.perf_counter() - start
        outputs = tuple(
            sorted(str(p.relative_to(self.root)) for p in folder.rglob("*") if p.is_file())
        )
        record = StageRecord(name, input_hash, outputs, summary, round(seconds, 3))
        self.records[name] = record
        self._manifest[name] = record
        self._write_manifest()
        self._say(f"[{name}] done in {seconds:.1f} s")
        return summary

    def output_digest(self, name: str) -> str:
        """Hash of a finished stage's output files: the input of the stages after it."""
        return tree_digest(self.root / name)

    # ---------------------------------------------------------------- internals
    def _read_manifest(self) -> dict[str, StageRecord]:
        path = self.root / MANIFEST
        if not path.exists():
            return {}
        try:
            data = json.loads(path.read_text())
            return {
                name: StageRecord(**{**value, "outputs": tuple(value["outputs"])})
                for name, value in data["stages"].items()
            }
        except (ValueError, KeyError, TypeError):
            return {}  # a damaged manifest only costs a re-run

    def _write_manifest(self) -> None:
        data = {
            "format": "teamdfa-pipeline/1",
            "stages": {name: asdict(record) for name, record in self._manifest.items()},
        }
        path = self.root / MANIFEST
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps(data, indent=2, default=str))
        os.replace(temporary, path)

    def _say(self, text: str) -> None:
        if self.echo:
            print(text, file=sys.stderr, flush=True)


def content_hash(value: Any) -> str:
    """SHA-256 of a canonical JSON rendering of ``value``."""
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def tree_digest(folder: str | os.PathLike) -> str:
    """SHA-256 over the relative paths and contents of every file under ``folder``."""
    folder = Path(folder)
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(str(path.relative_to(folder)).encode())
        digest.update(file_digest(path).encode())
    return digest.hexdigest()
