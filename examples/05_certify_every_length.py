"""Prove that a trained GRU runs its task automaton on event words of every length.

The shipped ternary distiller rounds its hidden state to {-1, 0, 1} after every step, so
it is a finite-state machine: the certificate search enumerates the grid points it can
reach and checks the sub-task at each one. It ends in a certificate (saved as JSON and
re-checked from the weights alone), or in a word that reaches a wrong point: a real
counterexample, replayed here on the torch model.
The same from the shell: teamdfa verify extract/pretrained/distiller-ternary builtin
--task T2 --certify --certificates DIR, then teamdfa check-certificate DIR/T2.json MODEL
Run: .venv/bin/python examples/05_certify_every_length.py
"""

import tempfile
from pathlib import Path

import torch
from teamdfa.automata.library import load_library
from teamdfa.extract.distill import load_pretrained, pretrained_commands
from teamdfa.verify.certify import (
    CertifyConfig,
    certify_task,
    check_certificate,
    load_certificate,
)

model = load_pretrained("distiller-ternary").double().eval()
commands = pretrained_commands("distiller-ternary")
library = load_library()
cfg = CertifyConfig(max_radius=0.0)

for task_id in ("T2", "multi-room", "sar/either"):
    command = commands[task_id]
    result = certify_task(model, library[task_id], command.embedding, cfg, task_id=task_id,
                          tokens=command.tokens, token_mask=command.token_mask)  # fmt: skip
    print(f"{task_id}: {result.summary()}")
    if result.certified:
        path = result.certificate.save(Path(tempfile.mkdtemp()) / "cert.json")
        check = check_certificate(load_certificate(path), model)
        print(f"  re-checked from {path.name}: valid={check.valid}, "
              f"{check.regions} grid points, decoder margin {check.min_decoder_margin:.2f}")  # fmt: skip
        continue
    word = result.failure.word  # the search's counterexample: replay it on torch
    events = model.config.events
    codes = [events.index("No event")] + [events.index(e) for e in word]
    with torch.no_grad():
        logits, _ = model(model.one_hot(torch.tensor([codes])),
                          torch.as_tensor(command.embedding, dtype=torch.float64)[None],
                          tokens=torch.as_tensor(command.tokens, dtype=torch.float64)[None],
                          token_mask=torch.as_tensor(command.token_mask)[None])  # fmt: skip
    print(f"  counterexample ({len(word)} events): {' . '.join(word)}")
    print(f"  torch replay ends on: {model.config.subtasks[int(logits[0, -1].argmax())]!r}")
