"""Each script in examples/ runs from a fresh checkout and prints what its docstring promises.

Subprocesses with ``TEAMDFA_EXAMPLE_QUICK=1`` (smaller checks, a few-second demo training).
An example whose modules are missing is skipped with the reason. Runtime about 25 s.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"

#: example -> (modules it needs, lines its output must contain)
CASES = {
    "01_specify_compose_diff.py": (
        ("teamdfa.automata.spec", "teamdfa.automata.product"),
        (
            "composed + minimized: 4",
            "shortest distinguishing word: ('Red', 'Blue')",
            "accepted: composed=True in order=False",
            "in_order is a special case of the composed task: True",
            "the composed task is a special case of in_order: False",
        ),
    ),
    "02_verify_model.py": (
        ("torch", "teamdfa.extract.compile", "teamdfa.verify.checks"),
        (
            "correct model: verified",
            "broken model: mismatch",
            "Purple . Flag lost",
            "spec: Find purple flag      gru: Bring flag to switch",
            "reproduces the difference",
        ),
    ),
    "04_your_own_words.py": (
        ("torch", "teamdfa.extract.embed", "teamdfa.verify.checks"),
        (
            "verified  retrieve-flag/blue-green: 'Blue flag first, green flag second",
            "verified  sar/mutex:",
            "mismatch  retrieve-flag/blue-green: 'Start with blue, follow with green",
            "reproduces the difference",
        ),
    ),
    "05_certify_every_length.py": (
        ("torch", "teamdfa.verify.certify"),
        (
            "T2: certified: 6 regions",
            "re-checked from cert.json: valid=True, 6 grid points",
            "multi-room: certified",
            "sar/either: not certified: mismatch",
            "counterexample (8 events): Target 2 found . Target 2 lifted",
            "torch replay ends on:",
        ),
    ),
    "03_rollout_from_command.py": (
        ("torch", "pymunk", "osqp", "teamdfa.policies.rollout", "teamdfa.policies.mappo"),
        (
            "training a demo policy",
            "command: 'Find the purple flag, and bring it to the switch.'",
            "success: [",
            "robot 0's sub-tasks:",
            "Find purple flag",
        ),
    ),
}


def _missing(modules) -> list[str]:
    missing = []
    for name in modules:
        try:
            if importlib.util.find_spec(name) is None:
                missing.append(name)
        except ModuleNotFoundError:
            missing.append(name)
    return missing


def test_every_example_is_tested():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_example_runs(name, tmp_path):
    modules, expected = CASES[name]
    missing = _missing(modules)
    if missing:
        pytest.skip(f"{name} needs {', '.join(missing)}, not in this tree yet")
    script = EXAMPLES / name
    source = script.read_text()
    assert len(source.splitlines()) <= 70, f"{name} should stay short"
    assert source.startswith('"""'), f"{name} starts with a docstring saying what it shows"
    env = {
        **os.environ,
        "TEAMDFA_EXAMPLE_QUICK": "1",
        "OMP_NUM_THREADS": "1",
        "TMPDIR": str(tmp_path),
    }
    done = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,  # examples do not depend on the working directory
        timeout=180,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    for line in expected:
        assert line in done.stdout, f"{name}: {line!r} not in output:\n{done.stdout}"
