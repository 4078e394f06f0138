"""Benchmark the distiller's memory at the 1,000-task scale: encoding and comparing commands.

Two measurements, each variant in a fresh subprocess that builds its inputs first and
then measures the call alone (its time, and its peak resident memory, ``ru_maxrss``,
above what was resident before it), on a synthetic float16 token table shaped like a
``procedural:1000`` dataset's (N commands x 126 MiniLM tokens x 384):

* ``encode``: the attention command encoder over every command of the table, as the
  check after the command pre-training does. ``ours``: :meth:`Distiller.encode_command`
  in passes of ``TOKEN_PASS`` commands; the peer ``one-pass``: the whole table in one
  pass (what it did before, 11 GB over the table at N = 20,000).
* ``similar``: the confusable-pair search of the evaluation over N pooled embeddings.
  ``ours``: 1,024 rows against all at a time; the peer ``whole-matrix``: the N x N
  similarities at once.

The ratio is the peer's extra memory over ours (each at least 10 MB). Both variants must
give the same result (a checksum of the features, the pairs found): a run whose results
differ is an error.

    python bench/distill_memory.py            # N = 20,000 commands (a minute, 14 GB)
    python bench/distill_memory.py --quick    # N = 1,200 (seconds)
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import types

import numpy as np
import torch

TOKENS, DIM = 126, 384


def _table(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    tokens = torch.empty((n, TOKENS, DIM), dtype=torch.float16)
    for lo in range(0, n, 100):  # small float32 chunks: little transient memory
        size = min(100, n - lo)
        tokens[lo : lo + size] = torch.from_numpy(
            rng.standard_normal((size, TOKENS, DIM), dtype=np.float32)
        )
    lengths = rng.integers(20, TOKENS + 1, n)
    mask = torch.from_numpy(np.arange(TOKENS)[None] < lengths[:, None])
    commands = torch.from_numpy(rng.standard_normal((n, DIM), dtype=np.float32))
    return commands, tokens, mask


def _encode(n: int, variant: str):
    """The inputs built; returns the call to measure (its result: a feature checksum)."""
    from teamdfa.extract import model as model_module
    from teamdfa.extract.model import Distiller, DistillerConfig

    if variant == "one-pass":
        model_module.TOKEN_PASS = n
    torch.manual_seed(0)
    config = DistillerConfig(
        events=tuple(f"e{i}" for i in range(19)),
        subtasks=tuple(f"s{i}" for i in range(3151)),
        command_encoder="attention",
    )
    model = Distiller(config).eval()
    commands, tokens, mask = _table(n)
    rows = torch.arange(n)

    def call():
        with torch.no_grad():
            out = model.encode_command(commands, tokens, mask, rows=rows)
        return (float(out.double().sum()),)

    return call


def _similar(n: int, variant: str):
    """The inputs built; returns the call to measure (its result: pairs and cosine sum)."""
    from teamdfa.extract import distill_eval

    if variant == "whole-matrix":
        distill_eval._SIMILARITY_ROWS = n
    rng = np.random.default_rng(0)
    owner = np.arange(n) // 26  # 26 commands a task, as the procedural templates give
    tasks = int(owner[-1]) + 1
    vectors = rng.standard_normal((tasks, DIM)).astype(np.float32)[owner]
    vectors += 0.05 * rng.standard_normal((n, DIM)).astype(np.float32)
    vectors[1::97] = vectors[0::97][: len(vectors[1::97])]  # commands shared across tasks
    data = types.SimpleNamespace(
        command_embeddings=vectors, command_task=owner, task_ids=[f"t{i}" for i in range(tasks)]
    )

    def call():
        pairs = distill_eval._confusable(data, None, 0.98)
        return float(len(pairs)), float(sum(p["max_cosine"] for p in pairs))

    return call


def _resident_bytes() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * resource.getpagesize()


def _child(kind: str, n: int, variant: str) -> dict:
    """Build the inputs, then measure the call alone: its time and its peak above the
    memory resident before it (inputs, model, imports)."""
    torch.set_num_threads(1)
    call = (_encode if kind == "encode" else _similar)(n, variant)
    before = _resident_bytes()
    started = time.perf_counter()
    result = call()
    seconds = time.perf_counter() - started
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
    return {"peak_gb": peak / 1e9, "extra_gb": max(0, peak - before) / 1e9, "s": seconds,
            "result": result}  # fmt: skip


VARIANTS = {"encode": ("ours", "one-pass"), "similar": ("ours", "whole-matrix")}


def run(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 1,200 (CI smoke)")
    parser.add_argument("--commands", type=int, default=None, help="N (default 20,000)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON")
    parser.add_argument(
        "--child", nargs=3, metavar=("KIND", "N", "VARIANT"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.child:
        kind, n, variant = args.child
        print(json.dumps(_child(kind, int(n), variant)))
        return []
    n = args.commands or (1200 if args.quick else 20_000)
    rows = []
    for kind, variants in VARIANTS.items():
        measured = {}
        for variant in variants:
            done = subprocess.run(
                [sys.executable, __file__, "--child", kind, str(n), variant],
                capture_output=True,
                text=True,
                check=False,
            )
            if done.returncode != 0:
                raise SystemExit(f"{kind} {variant}: {done.stderr.strip().splitlines()[-1]}")
            measured[variant] = json.loads(done.stdout.strip().splitlines()[-1])
        ours, peer = (measured[v] for v in variants)
        if not np.allclose(ours["result"], peer["result"], rtol=1e-9, atol=1e-9):
            raise SystemExit(
                f"{kind}: {variants[0]} gave {ours['result']}, {variants[1]} {peer['result']}"
            )
        for variant in variants:
            m = measured[variant]
            rows.append({"kind": kind, "variant": variant, "commands": n,
                         "extra_gb": m["extra_gb"], "peak_gb": m["peak_gb"], "s": m["s"]})  # fmt: skip
        ours_row, peer_row = rows[-2], rows[-1]
        # below 10 MB the peaks are page noise: both floored there (tiny N gives 1.0)
        ours_row["ratio"] = max(peer_row["extra_gb"], 0.01) / max(ours_row["extra_gb"], 0.01)
        peer_row["ratio"] = 1.0
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'kind':<8} {'variant':<13} {'commands':>8} {'extra GB':>9} {'peak GB':>8} "
              f"{'s':>6} {'ratio':>6}")  # fmt: skip
        for r in rows:
            print(f"{r['kind']:<8} {r['variant']:<13} {r['commands']:>8} {r['extra_gb']:>9.2f} "
                  f"{r['peak_gb']:>8.2f} {r['s']:>6.1f} {r['ratio']:>6.1f}")  # fmt: skip
        print(
            "ratio: the peer's extra memory over ours (the call's peak above what was resident before it)"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    run(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
