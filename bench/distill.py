"""Benchmark the distiller: training time to 100%, size, accuracy and inference speed.

Rows: the trained distiller, the exactly compiled GRU (``compile_dfas``, the peer whose
automaton is known) and the plain DFA table lookup (the reference semantics). The ratio
column is each row's inference time per step over the DFA lookup's.

    python bench/distill.py --quick                 # seconds: toy tasks, hashing embedder
    python bench/distill.py --dataset runs/ds_builtin --hidden 128 --encoder tokens
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch


def _toy_dataset():
    from teamdfa.automata.dfa import DFA
    from teamdfa.extract.dataset import DatasetConfig, TaskSpec, build_dataset
    from teamdfa.extract.embed import HashingEmbedder

    specs = []
    for colour in ("Red", "Blue", "Green"):
        dfa = DFA.from_dict(
            {
                f"find {colour}": {colour: "switch"},
                "switch": {"Switch": "goal", "Lost": f"find {colour}"},
                "goal": {},
            },
            events=[colour, "Switch", "Lost"],
            initial=f"find {colour}",
        )
        commands = (f"find the {colour.lower()} flag then the switch", f"{colour.lower()} first")
        specs.append(TaskSpec(colour.lower(), dfa, commands=commands, held_out=(colour,)))
    config = DatasetConfig(sequences_per_task=100, length=10, heldout_per_task=10)
    return build_dataset(specs, config, embedder=HashingEmbedder(dim=32))


def run(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny CI smoke (seconds)")
    parser.add_argument("--dataset", default=None, help="dataset folder (default: toy tasks)")
    parser.add_argument("--hidden", type=int, default=24)
    parser.add_argument("--encoder", default="mlp", choices=["mlp", "tokens"])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)

    from teamdfa.extract.compile import compile_dfas
    from teamdfa.extract.dataset import load_dataset
    from teamdfa.extract.distill import TrainConfig, model_config_for, train
    from teamdfa.extract.distill_eval import predict

    data = _toy_dataset() if args.dataset is None else load_dataset(args.dataset)
    cfg = TrainConfig(
        steps=200 if args.quick else args.steps,
        batch_size=32 if args.quick else 64,
        fresh_batch_size=8 if args.quick else 64,
        max_length=20 if args.quick else 100,
        lr=1e-2 if args.quick else 5e-3,
        eval_every=25 if args.quick else 100,
        val_long_factor=2 if args.quick else 10,
        threads=1 if args.quick else args.threads,
        progress=False,
    )
    shape = {"hidden": args.hidden, "command_encoder": args.encoder}
    if args.quick:
        shape.update(command_hidden=(16,), command_dim=8)
    result = train(cfg, data, model_config=model_config_for(data, **shape))

    rows = data.indices("test")
    events, truth, command = data.events[rows], data.subtasks[rows], data.command[rows]
    torch.set_num_threads(1)

    def timed(fn):
        start = time.perf_counter()
        out = fn()
        return out, (time.perf_counter() - start) / events.size * 1e6

    pred, trained_us = timed(lambda: predict(result.model, data, events, command))
    table_pred, table_us = timed(lambda: data.walk.run(data.task[rows], events)[1])
    exact_model = None
    first = np.array([data.train_commands(t)[0] for t in range(data.n_tasks)])
    try:
        from teamdfa.automata.dfa import DFA

        dfas = [
            DFA.from_table(
                data.walk.table[t, : data.walk.n_states[t]],
                data.event_names,
                initial=int(data.walk.initial[t]),
                labels=[
                    data.subtask_names[c] for c in data.walk.state_class[t, : data.walk.n_states[t]]
                ],
            )
            for t in range(data.n_tasks)
        ]
        exact_model = compile_dfas(
            dfas,
            data.command_embeddings[first],
            events=data.event_names,
            subtasks=data.subtask_names,
            dtype=torch.float32,
        )
    except ValueError:  # commands that pooled embeddings cannot tell apart
        pass
    table = [
        {
            "method": f"distiller (trained, {result.steps} steps, {result.wall_s:.1f} s)",
            "params": result.parameters,
            "test_seq_acc": float((pred == truth).all(1).mean()),
            "us_per_step": trained_us,
        },
        {
            "method": "DFA table lookup",
            "params": 0,
            "test_seq_acc": float((table_pred == truth).all(1).mean()),
            "us_per_step": table_us,
        },
    ]
    if exact_model is not None:
        exact_command = first[data.task[rows]]
        exact_pred, exact_us = timed(lambda: predict(exact_model, data, events, exact_command))
        table.insert(
            1,
            {
                "method": "compiled GRU (exact)",
                "params": exact_model.parameter_count(),
                "test_seq_acc": float((exact_pred == truth).all(1).mean()),
                "us_per_step": exact_us,
            },
        )
    print(f"{'method':<48} {'params':>9} {'test seq acc':>13} {'us/step':>9} {'ratio':>8}")
    for row in table:
        ratio = row["us_per_step"] / max(table_us, 1e-9)
        row["ratio_vs_table"] = ratio
        print(
            f"{row['method']:<48} {row['params']:>9,} {row['test_seq_acc']:>13.4f} "
            f"{row['us_per_step']:>9.3f} {ratio:>8.1f}"
        )
    return table


if __name__ == "__main__":
    run(sys.argv[1:])
