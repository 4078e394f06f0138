"""The one error type for bad automata input.

Every malformed spec, unknown event or state, duplicate name, nondeterministic
transition or unreadable file raises :class:`SpecError`, whose message names
the offending item and, where known, the file and line it came from. The CLI
turns it into one line on stderr and exit code 2.
"""

from __future__ import annotations

__all__ = ["SpecError"]


class SpecError(ValueError):
    """Bad automaton input: the message names the offending item and its place.

    Attributes:
        item: the offending name or value, where there is one.
        source: the file (or other source) the input came from, if known.
        line: 1-based line number in ``source``, if known.

    Examples:
        >>> str(SpecError("unknown event 'Bleu'", source="task.yaml", line=7))
        "task.yaml:7: unknown event 'Bleu'"
    """

    def __init__(
        self,
        message: str,
        *,
        item: object = None,
        source: str | None = None,
        line: int | None = None,
    ) -> None:
        self.message = message
        self.item = item
        self.source = source
        self.line = line
        super().__init__(self._format())

    def _format(self) -> str:
        if self.source and self.line:
            return f"{self.source}:{self.line}: {self.message}"
        if self.source:
            return f"{self.source}: {self.message}"
        return self.message

    def located(self, source: str | None = None, line: int | None = None) -> SpecError:
        """The same error with a source/line filled in where it had none."""
        return SpecError(
            self.message,
            item=self.item,
            source=self.source or source,
            line=self.line or line,
        )
