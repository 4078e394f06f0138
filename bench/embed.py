"""Benchmark: sentence-embedding throughput and model load time of the MiniLM embedder.

Every variant embeds the *same* list of procedurally generated robot-team commands
("Bring the red flag to the switch, then ...") on one CPU thread:

* ``peer-st-encode``: the peer, ``SentenceTransformer.encode`` called directly on the
  bundled all-MiniLM-L6-v2 (same batch size, normalized);
* ``ours-minilm``: :class:`teamdfa.extract.embed.MiniLMEmbedder` (the wrapper's overhead);
* ``ours-minilm-tokens``: its per-token embeddings (``embed_tokens``);
* ``ours-cached-cold`` / ``ours-cached-hit``: :class:`~teamdfa.extract.embed.CachedEmbedder`
  on an empty cache (embed + safetensors shard write), then the same texts again;
* ``ours-hashing``: the model-free :class:`~teamdfa.extract.embed.HashingEmbedder`.

The load row reports import + load time of the model (a warm import when torch was
already imported by the same process). Run ``python bench/embed.py`` (under a minute)
or ``--quick`` (a few seconds after the model load).
"""

from __future__ import annotations

import argparse
import random
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from teamdfa.extract.embed import CachedEmbedder, HashingEmbedder, MiniLMEmbedder

COLOURS = ("red", "green", "blue", "purple")
STEPS = (
    "find the {c} flag",
    "bring the {c} flag to the switch",
    "go to the goal",
    "press the yellow switch",
    "search wide for the base",
    "hold a tight formation around the {c} marker",
    "rescue target {n} and carry it to bay {m}",
)
JOINS = (", then ", " and after that ", "; once done, ", " before you ")


@dataclass(frozen=True)
class BenchRow:
    """Throughput of one variant."""

    variant: str
    sentences: int
    seconds: float

    @property
    def per_second(self) -> float:
        """Sentences embedded per second."""
        return self.sentences / self.seconds if self.seconds > 0 else float("inf")


def commands(n: int, seed: int = 0) -> list[str]:
    """``n`` distinct procedurally generated commands (1 to 4 chained steps)."""
    rng = random.Random(seed)
    out: dict[str, None] = {}
    while len(out) < n:
        parts = [
            rng.choice(STEPS).format(
                c=rng.choice(COLOURS), n=rng.randint(1, 3), m=rng.randint(1, 3)
            )
            for _ in range(rng.randint(1, 4))
        ]
        text = parts[0]
        for part in parts[1:]:
            text += rng.choice(JOINS) + part
        out[text[0].upper() + text[1:] + "."] = None
    return list(out)


def _time(function: Callable[[], object], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - start)
    return best


def run(
    n_sentences: int = 512, batch_size: int = 64, repeats: int = 2
) -> tuple[float, list[BenchRow]]:
    """Load time (seconds) and one row per variant, on one torch thread."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        start = time.perf_counter()
        from teamdfa.extract.embed import MiniLMConfig

        embedder = MiniLMEmbedder(MiniLMConfig(batch_size=batch_size))
        load_s = time.perf_counter() - start
        texts = commands(n_sentences)
        embedder.embed(texts[:8])  # warm-up
        model = embedder.model
        rows = [
            BenchRow(
                "peer-st-encode",
                len(texts),
                _time(
                    lambda: model.encode(
                        texts,
                        batch_size=batch_size,
                        normalize_embeddings=True,
                        convert_to_numpy=True,
                        show_progress_bar=False,
                    ),
                    repeats,
                ),
            ),
            BenchRow("ours-minilm", len(texts), _time(lambda: embedder.embed(texts), repeats)),
            BenchRow(
                "ours-minilm-tokens", len(texts), _time(lambda: embedder.embed_tokens(texts), 1)
            ),
        ]
        with tempfile.TemporaryDirectory() as folder:
            cached = CachedEmbedder(embedder, folder)
            rows.append(
                BenchRow("ours-cached-cold", len(texts), _time(lambda: cached.embed(texts), 1))
            )
            rows.append(
                BenchRow("ours-cached-hit", len(texts), _time(lambda: cached.embed(texts), repeats))
            )
        hashing = HashingEmbedder(64)
        rows.append(
            BenchRow("ours-hashing", len(texts), _time(lambda: hashing.embed(texts), repeats))
        )
    finally:
        torch.set_num_threads(threads)
    return load_s, rows


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark and print its table; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI smoke: 64 sentences, 1 repeat")
    parser.add_argument("--sentences", type=int, default=None, help="sentences per variant")
    parser.add_argument("--batch-size", type=int, default=64)
    args = parser.parse_args(argv)
    n = args.sentences or (64 if args.quick else 512)
    load_s, rows = run(n, args.batch_size, repeats=1 if args.quick else 3)
    peer = next(row for row in rows if row.variant == "peer-st-encode")
    print(f"MiniLM import + load: {load_s:.2f} s   (1 torch thread, batch {args.batch_size})")
    print(f"{'variant':<22}{'sentences':>10}{'seconds':>10}{'sent/s':>11}{'vs peer':>11}")
    for row in rows:
        ratio = row.per_second / peer.per_second
        print(
            f"{row.variant:<22}{row.sentences:>10}{row.seconds:>10.3f}"
            f"{row.per_second:>11.1f}{ratio:>10.2f}x"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
