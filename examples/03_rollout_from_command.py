"""Roll out a robot team from a natural-language command.

Each robot embeds the command, steps its own copy of the GRU on the events it and its
neighbours see, and a GATv2 policy reads the GRU state to pick its sub-task's motion,
behind a QP safety filter. Run with a trained checkpoint (`teamdfa train ... -o DIR`):
    .venv/bin/python examples/03_rollout_from_command.py DIR ["your command"]
or with `shipped` for the retrieve-the-flag policy that comes with the package (single-flag
tasks: it succeeds in about 60% of episodes). Without an argument it first trains a small
demo policy (a minute or two): expect it to move, not to succeed (TEAMDFA_EXAMPLE_QUICK=1:
a few seconds, for the tests).
"""

import os
import sys
import tempfile
from itertools import groupby

try:
    from teamdfa.policies.mappo import MAPPOConfig, train
    from teamdfa.policies.rollout import rollout_command
except ImportError as error:  # the policy layer needs torch, pymunk, osqp (teamdfa[all])
    sys.exit(f"this example needs the policy layer: {error}; pip install 'teamdfa[all]'")

quick = os.environ.get("TEAMDFA_EXAMPLE_QUICK") == "1"
command = sys.argv[2] if len(sys.argv) > 2 else "Find the purple flag, and bring it to the switch."
if len(sys.argv) > 1 and sys.argv[1] == "shipped":
    from importlib.resources import files

    checkpoint = str(files("teamdfa.policies") / "pretrained" / "retrieve-flag")
elif len(sys.argv) > 1:
    checkpoint = sys.argv[1]
else:
    checkpoint = tempfile.mkdtemp(prefix="teamdfa-demo-policy-")
    frames = 64 if quick else 60_000
    print(f"no checkpoint given: training a demo policy for {frames} frames into {checkpoint}")
    # The GRU is compiled exactly from the task's automaton; "hashing" is a model-free
    # embedder (the real runs use MiniLM).
    cfg = MAPPOConfig(
        scenario="retrieve_flag",
        tasks=("retrieve-flag/purple",),
        n_envs=4 if quick else 32,
        rollout_steps=8 if quick else 64,
        total_frames=frames,
        n_minibatches=2,
        update_epochs=1 if quick else 4,
        embedder="hashing",
        progress=not quick,
        log_dir=checkpoint,
    )
    train(cfg)

# The whole loop: embed, project, per-robot GRU copies, policy, safety filter, physics.
stats = rollout_command(command, checkpoint, n_episodes=2, max_steps=30 if quick else 400)
print(f"\ncommand: {command!r}")
print(f"success: {stats.success.tolist()} after {stats.steps.tolist()} steps")
print(f"robot-robot contacts per 1000 robot-steps: {stats.contacts_per_1000:.2f}")
print(f"inference {stats.inference_s:.2f} s, safety filter {stats.filter_s:.2f} s (all steps)")
# Robot 0's sub-task as its own GRU copy decoded it, step by step (runs collapsed).
print("robot 0's sub-tasks:")
for subtask, run in groupby(stats.subtask_trace[0]):
    print(f"  {len(list(run)):4d} steps  {subtask}")
