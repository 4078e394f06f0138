"""A small content-addressed, on-disk JSON cache with atomic writes.

Used by the LMM client (:mod:`teamdfa.extract.lmm`) so that the dataset phase
queries the language model once and re-runs offline from disk. A value is
stored under the SHA-256 of a canonical JSON rendering of its *key material*
(for the LMM: model, full message list, sampling settings), so equal requests
hit the same file whatever process or machine made them. Files are written to
a temporary name in the same folder and renamed into place, so a crash or a
concurrent writer never leaves a half-written entry; a file that does not
parse is treated as a miss, never unpickled or evaluated.

Examples:
    >>> import tempfile
    >>> cache = JsonCache(tempfile.mkdtemp())
    >>> key = content_key({"model": "m", "prompt": "hi"})
    >>> cache.get(key) is None
    True
    >>> cache.put(key, {"answer": "hello"})
    >>> cache.get(key)
    {'answer': 'hello'}
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

__all__ = [
    "JsonCache", "atomic_path", "atomic_write_bytes", "canonical_json", "content_key",
    "file_sha256",
]  # fmt: skip


def canonical_json(value: Any) -> str:
    """A deterministic JSON rendering: sorted keys, no whitespace, UTF-8 kept.

    Examples:
        >>> canonical_json({"b": 1, "a": [1, 2]})
        '{"a":[1,2],"b":1}'
    """
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


def content_key(value: Any) -> str:
    """SHA-256 hex digest of :func:`canonical_json` of ``value``.

    Examples:
        >>> content_key({"a": 1}) == content_key({"a": 1})
        True
        >>> len(content_key("x"))
        64
    """
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file and :func:`os.replace`.

    Readers see either the old file or the complete new one, never a partial one. The
    file gets the usual ``0o644`` permissions (``mkstemp`` alone would leave ``0o600``).
    """
    with atomic_path(path) as temporary, open(temporary, "wb") as file:
        file.write(data)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path beside ``path`` to write the new file to (for writers that take a
    file name, e.g. ``safetensors``' ``save_file``, which streams instead of building the
    bytes in memory): on a clean exit it is synced and renamed onto ``path`` (``0o644``),
    on an error removed, so ``path`` is always the old file or the complete new one.

    Examples:
        >>> import tempfile
        >>> target = Path(tempfile.mkdtemp()) / "x.txt"
        >>> with atomic_path(target) as temporary:
        ...     _ = temporary.write_text("new")
        >>> target.read_text(), sorted(p.name for p in target.parent.iterdir())
        ('new', ['x.txt'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(handle)
    temporary = Path(name)
    try:
        yield temporary
        with open(temporary, "rb+") as file:
            os.fsync(file.fileno())
        os.chmod(temporary, 0o644)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def file_sha256(path: str | os.PathLike[str], chunk: int = 1 << 24) -> str:
    """SHA-256 hex digest of a file's bytes, read in chunks (a file of gigabytes is
    hashed without being held in memory).

    Examples:
        >>> import tempfile
        >>> path = Path(tempfile.mkdtemp()) / "x"
        >>> _ = path.write_bytes(b"abc")
        >>> file_sha256(path) == hashlib.sha256(b"abc").hexdigest()
        True
    """
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        while block := file.read(chunk):
            digest.update(block)
    return digest.hexdigest()


class JsonCache:
    """JSON values stored as ``<root>/<key[:2]>/<key>.json``.

    Args:
        root: the cache folder (created on first write).
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def path(self, key: str) -> Path:
        """Where the entry for ``key`` lives (whether or not it exists)."""
        if len(key) < 3 or not all(c in "0123456789abcdef" for c in key):
            raise ValueError(f"cache keys are lowercase hex digests, got {key!r}")
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> Any | None:
        """The stored value, or None on a miss (or an unreadable entry)."""
        try:
            text = self.path(key).read_text(encoding="utf-8")
        except (FileNotFoundError, NotADirectoryError):
            return None
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            return None

    def put(self, key: str, value: Any) -> None:
        """Store ``value`` (JSON-serialisable) under ``key``, atomically."""
        data = json.dumps(value, ensure_ascii=False, indent=1, sort_keys=True).encode("utf-8")
        atomic_write_bytes(self.path(key), data)

    def __contains__(self, key: str) -> bool:
        return self.path(key).is_file()

    def __len__(self) -> int:
        if not self.root.is_dir():
            return 0
        return sum(1 for _ in self.root.glob("??/*.json"))
