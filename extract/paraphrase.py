"""Text-level command augmentation: new training paraphrases by synonym substitution.

A task's training commands are few (about 50 per task in the built-in library), and a
model trained on them reads a held-out paraphrase by whatever part it has seen most:
"Find and bring the red flag to the button, then reach the objective." was read as the
*find the flag* waypoint task, because the training commands that carry a flag to the
button never start with "Find and bring". Swapping interchangeable phrases ("switch",
"button", "actuator"; "carry the", "bring the", "haul the") in the training commands
gives the encoder more of the ways a command is put, at no cost at run time.

Synonym groups belong to a scenario's vocabulary (in search-and-rescue a *target* is a
casualty, in retrieve-the-flag it is the goal), so each library file lists its own
groups and a task carries the groups of its file (:attr:`Task.synonyms`).

Rules:

* a phrase matches whole words only, case-insensitively; a capital first letter is kept;
* overlapping matches go to the longest phrase (``"medical bay"`` before ``"bay"``);
* a variant changes at least one matched phrase, each to another phrase of its group;
* variants in ``exclude`` (compared after :func:`normalize`) are never returned: the
  dataset excludes every held-out paraphrase and every other task's command, so the
  augmentation neither leaks the held-out split nor gives one sentence two tasks.

Examples:
    >>> import numpy as np
    >>> groups = (("the switch", "the button"), ("carry", "bring"))
    >>> synonym_variants("Carry the flag to the switch.", groups, 3, np.random.default_rng(0))
    ('Carry the flag to the button.', 'Bring the flag to the button.', 'Bring the flag to the switch.')
    >>> synonym_variants("Go to the goal.", groups, 3, np.random.default_rng(0))
    ()
"""

from __future__ import annotations

import re
import string
from collections.abc import Collection, Sequence

import numpy as np

__all__ = ["SynonymError", "check_groups", "normalize", "synonym_sites", "synonym_variants"]

#: Tries per requested variant before giving up (small sentences have few variants).
_TRIES_PER_VARIANT = 8

_PUNCTUATION = str.maketrans("", "", string.punctuation)


class SynonymError(ValueError):
    """A synonym table that cannot be used: the message names the group or phrase."""


def normalize(text: str) -> str:
    """Lower case, punctuation dropped, whitespace collapsed: what two commands must
    share to count as the same sentence."""
    return " ".join(text.lower().translate(_PUNCTUATION).split())


def check_groups(groups: Sequence[Sequence[str]]) -> tuple[tuple[str, ...], ...]:
    """``groups`` as tuples, or :class:`SynonymError` naming the first bad group.

    A group needs two or more distinct non-empty phrases, and a phrase may belong to one
    group only (otherwise a substitution could change its sense: "trigger" the noun and
    "trigger" the verb).
    """
    out = []
    owner: dict[str, int] = {}
    for g, group in enumerate(groups):
        if isinstance(group, str) or not isinstance(group, Sequence):
            raise SynonymError(f"synonym group {g} is not a list of phrases: {group!r}")
        phrases = tuple(group)
        keys = [normalize(p) for p in phrases if isinstance(p, str)]
        if len(keys) != len(phrases) or not all(keys):
            raise SynonymError(f"synonym group {g} has an empty or non-text phrase: {group!r}")
        if len(set(keys)) < 2:
            raise SynonymError(f"synonym group {g} needs two or more distinct phrases: {group!r}")
        for key in keys:
            if owner.setdefault(key, g) != g:
                raise SynonymError(
                    f"phrase {key!r} is in synonym groups {owner[key]} and {g}; "
                    "a phrase may belong to one group only"
                )
        out.append(phrases)
    return tuple(out)


def synonym_sites(text: str, groups: Sequence[Sequence[str]]) -> list[tuple[int, int, int]]:
    """Non-overlapping matches ``(start, end, group)`` in ``text``, left to right.

    Where matches overlap, the longest phrase wins (then the leftmost).
    """
    found = []
    for g, group in enumerate(groups):
        for phrase in group:
            pattern = r"(?<!\w)" + r"\s+".join(map(re.escape, phrase.split())) + r"(?!\w)"
            for m in re.finditer(pattern, text, flags=re.IGNORECASE):
                found.append((m.start(), m.end(), g))
    found.sort(key=lambda s: (-(s[1] - s[0]), s[0]))
    taken: list[tuple[int, int, int]] = []
    for site in found:
        if all(site[1] <= t[0] or site[0] >= t[1] for t in taken):
            taken.append(site)
    return sorted(taken)


def synonym_variants(
    text: str,
    groups: Sequence[Sequence[str]],
    n: int,
    rng: np.random.Generator,
    *,
    exclude: Collection[str] = (),
) -> tuple[str, ...]:
    """Up to ``n`` distinct new paraphrases of ``text`` by synonym substitution.

    Each variant rewrites a random non-empty subset of the matched phrases (each site
    kept with probability 1/2, at least one rewritten). ``exclude`` holds normalized
    sentences that must not be produced (``text`` itself is always excluded). Fewer than
    ``n`` come back when the sentence has fewer variants, or they are excluded.
    """
    if n <= 0:
        return ()
    sites = synonym_sites(text, groups)
    if not sites:
        return ()
    seen = {normalize(text)}
    out: list[str] = []
    for _ in range(n * _TRIES_PER_VARIANT):
        if len(out) == n:
            break
        rewrite = rng.random(len(sites)) < 0.5
        if not rewrite.any():
            rewrite[rng.integers(len(sites))] = True
        pieces, cursor = [], 0
        for (start, end, g), change in zip(sites, rewrite, strict=True):
            pieces.append(text[cursor:start])
            original = text[start:end]
            if change:
                others = [p for p in groups[g] if normalize(p) != normalize(original)]
                pieces.append(_match_case(others[rng.integers(len(others))], original))
            else:
                pieces.append(original)
            cursor = end
        pieces.append(text[cursor:])
        variant = "".join(pieces)
        key = normalize(variant)
        if key in seen or key in exclude:
            continue
        seen.add(key)
        out.append(variant)
    return tuple(out)


def _match_case(phrase: str, original: str) -> str:
    """``phrase`` with ``original``'s capital first letter (if it had one)."""
    if original[:1].isupper():
        return phrase[:1].upper() + phrase[1:]
    return phrase
