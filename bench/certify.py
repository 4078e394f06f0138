"""Benchmark: unbounded certificates for the built-in tasks, and none for seeded faults.

Three parts, each a table:

* **compiled**: every built-in task compiled exactly into a GRU (``compile_dfa``, the
  "must certify" case): certified fraction, regions, seconds per task, certified
  embedding radius; peer: the verifier's bounded exhaustive check (depth ``--depth``,
  :func:`teamdfa.verify.checks.verify_task` with sampling and extraction off), measured
  in the same run: it proves far less (words up to the depth only);
* **faults**: seeded faults (``mutate_transition`` before ``compile_dfa``, and
  ``perturb_weights`` where a replayed counterexample shows the perturbed model wrong),
  with a continuous state and with the state rounded to {-1, 0, 1} (``state_levels=1``,
  the exact grid search): certificates issued (target: zero);
* **trained** (``--model DIR``): for each task that verifies by extraction
  (``verify_task``), the certificate verdict and time (target: >= 80% certified, each
  <= 10 s on 2 cores).

Usage::

    python bench/certify.py [--quick] [--model runs/m] [--tasks T0 T2 ...] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a few small tasks (CI smoke)")
    parser.add_argument("--model", default=None, help="a trained distiller folder")
    parser.add_argument("--tasks", nargs="*", default=None, help="task ids (default: all)")
    parser.add_argument("--depth", type=int, default=4, help="bounded-check depth of the peer")
    parser.add_argument("--faults", type=int, default=3, help="mutants per task")
    parser.add_argument("--time-limit", type=float, default=10.0, help="seconds per task")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from teamdfa.automata.library import load_library
    from teamdfa.extract.compile import compile_dfa
    from teamdfa.verify.certify import CertifyConfig, certify_task
    from teamdfa.verify.checks import VerifyConfig, verify_task
    from teamdfa.verify.faults import FaultError, mutate_transition, perturb_weights

    library = load_library()
    ids = args.tasks or (["T3", "multi-room/from-room-4", "T0"] if args.quick else library.ids)
    tasks = [library[i] for i in ids]
    cfg = CertifyConfig(time_limit_s=args.time_limit, max_radius=1.0,
                        radius_steps=2 if args.quick else 6)  # fmt: skip
    peer_cfg = VerifyConfig(depth=args.depth, samples=0, extraction="none", long_factors=(),
                            drop_samples=0, paraphrase_samples=0, progress=False)  # fmt: skip
    events = library[ids[0]].dfa.events

    print("## compiled built-in tasks (certify: must succeed)\n")
    print("| task | hidden | certified | regions | certify s | radius | "
          f"peer: bounded d={args.depth} s | ratio |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    totals = {"certified": 0, "ours": 0.0, "peer": 0.0}
    for task in tasks:
        model = compile_dfa(task.dfa, events=events)
        result = certify_task(model, task, None, cfg)
        start = time.perf_counter()
        verdict = verify_task(model, task.dfa, None, peer_cfg)
        peer = time.perf_counter() - start
        ours = result.seconds + result.radius_seconds
        totals["certified"] += result.certified
        totals["ours"] += ours
        totals["peer"] += peer
        print(f"| {task.id} | {model.config.hidden} | {result.certified} | {result.regions} | "
              f"{ours:.2f} | {result.radius} | {peer:.2f} ({verdict.status}) | "
              f"{ours / max(peer, 1e-9):.2f} |")  # fmt: skip
    print(f"\ncompiled: {totals['certified']}/{len(tasks)} certified; "
          f"{totals['ours']:.1f} s ours vs {totals['peer']:.1f} s peer\n")  # fmt: skip

    print("## seeded faults (certificates issued must be 0)\n")
    print("| fault | state | models | known wrong | certified |")
    print("|---|---|---|---|---|")
    fault_cfg = CertifyConfig(time_limit_s=args.time_limit, radius=False)
    faults_issued = 0
    # Continuous and quantized (the state rounded to {-1, 0, 1}: the exact grid search).
    for levels, state in ((0, "continuous"), (1, "ternary")):
        issued, wrong_total, models_total = 0, 0, 0
        for task in tasks:
            for seed in range(args.faults):
                try:
                    mutation = mutate_transition(task.dfa, seed, events=task.relevant_events)
                except FaultError:
                    continue
                model = _with_levels(compile_dfa(mutation.dfa, events=events), levels)
                models_total += 1
                wrong_total += 1
                issued += certify_task(model, task, None, fault_cfg).certified
        print(f"| mutated transition | {state} | {models_total} | {wrong_total} | {issued} |")
        perturbed_wrong = perturbed_issued = perturbed_total = 0
        for task in tasks[: 2 if args.quick else len(tasks)]:
            for seed in range(args.faults):
                model = perturb_weights(compile_dfa(task.dfa, events=events), 1.0 + seed, seed,
                                        parameters=("gru.",))  # fmt: skip
                model = _with_levels(model, levels)
                perturbed_total += 1
                verdict = verify_task(model, task.dfa, None, peer_cfg)
                known_wrong = verdict.status == "mismatch"
                certified = certify_task(model, task, None, fault_cfg).certified
                perturbed_wrong += known_wrong
                perturbed_issued += certified and known_wrong
        print(f"| perturbed weights (known wrong by a replayed word) | {state} | "
              f"{perturbed_total} | {perturbed_wrong} | {perturbed_issued} |")  # fmt: skip
        faults_issued += issued + perturbed_issued
    print()

    if args.model:
        _trained(args, library, ids, cfg)
    return 0 if faults_issued == 0 else 1


def _with_levels(model, levels: int):
    """The model with its state rounded to the grid k / levels (0: unchanged)."""
    import dataclasses

    if levels:
        model.config = dataclasses.replace(model.config, state_levels=levels)
    return model


def _trained(args, library, ids, cfg) -> None:
    from teamdfa.extract.checkpoint import load_model
    from teamdfa.extract.embed import MiniLMEmbedder
    from teamdfa.verify.certify import certify_task
    from teamdfa.verify.checks import VerifyConfig, verify_task

    model = load_model(args.model).double().eval()
    embedder = MiniLMEmbedder()
    vcfg = VerifyConfig(depth=3, samples=1000, long_samples=4, drop_samples=0,
                        paraphrase_samples=0, progress=False)  # fmt: skip
    print(f"## trained distiller {args.model} (hidden {model.config.hidden})\n")
    print("| task | verify (extraction) | certified | regions | seconds | radius | failure |")
    print("|---|---|---|---|---|---|---|")
    verified = certified = 0
    for task_id in ids:
        task = library[task_id]
        command = task.commands[0]
        embedding = np.asarray(embedder.embed([command])[0], dtype=np.float64)
        extra = {}
        if model.config.command_encoder == "tokens":
            batch = embedder.embed_tokens([command])
            extra = {"tokens": batch.vectors[0], "token_mask": batch.mask[0]}
        verdict = verify_task(model, task, embedding, vcfg, **extra)
        result = certify_task(model, task, embedding, cfg, **extra)
        verified += verdict.status == "verified"
        certified += result.certified and verdict.status == "verified"
        failure = "" if result.failure is None else f"{result.failure.reason} @ " \
            f"{result.failure.state} / {result.failure.event}"  # fmt: skip
        print(f"| {task_id} | {verdict.status} | {result.certified} | {result.regions} | "
              f"{result.seconds + result.radius_seconds:.2f} | {result.radius} | {failure} |")  # fmt: skip
    print(f"\ntrained: {certified}/{verified} of the tasks that verify are certified")


if __name__ == "__main__":
    sys.exit(main())
