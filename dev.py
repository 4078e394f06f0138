#!/usr/bin/env python3
"""Set up a local ``.venv`` and run the demo or the tests: the README's Quick start.

    python3 dev.py demo     # the whole pipeline on the built-in default
    python3 dev.py test     # the test suite (what CI runs)

Needs only Python >= 3.11. The first run creates ``.venv`` beside this file and
installs teamdfa with every extra (CPU torch) and the benchmark peers; later runs
reinstall only when ``pyproject.toml`` changed. Extra arguments are passed on (to ``teamdfa demo`` or
to pytest).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
STAMP = VENV / ".teamdfa-installed"
# A CPU build of torch: a plain `pip install torch` on Linux pulls several GB of CUDA.
# Override with TEAMDFA_TORCH="torch>=2.3" (or a CUDA build) on a machine that wants one.
TORCH = os.environ.get("TEAMDFA_TORCH", "torch==2.13.0")


def python() -> Path:
    return VENV / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def ensure_venv() -> None:
    if sys.version_info < (3, 11):  # noqa: UP036 (dev.py may run on an older python3)
        sys.exit(f"teamdfa needs Python >= 3.11, this is {sys.version.split()[0]}")
    if not python().exists():
        print(f"creating {VENV} ...", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    wanted = hashlib.sha256((ROOT / "pyproject.toml").read_bytes() + TORCH.encode()).hexdigest()
    if STAMP.exists() and STAMP.read_text() == wanted:
        return
    pip = [str(python()), "-m", "pip", "install", "--disable-pip-version-check", "-q"]
    print(f"installing {TORCH} and teamdfa[all,test,bench] into {VENV} ...", flush=True)
    probe = subprocess.run([str(python()), "-c", "import torch"], capture_output=True)
    if probe.returncode != 0:
        subprocess.run([*pip, TORCH], check=True)
    subprocess.run([*pip, "-e", f"{ROOT}[all,test,bench]"], check=True)
    STAMP.write_text(wanted)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in ("demo", "test"):
        print(__doc__.strip())
        return 2
    ensure_venv()
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    if argv[0] == "demo":
        command = [str(VENV / "bin" / "teamdfa"), "demo", *argv[1:]]
        return subprocess.run(command, cwd=ROOT, env=env).returncode
    command = [str(VENV / "bin" / "pytest"), *argv[1:]]
    code = subprocess.run(command, cwd=ROOT, env=env).returncode
    # pytest exits 5 when it collected no test: nothing ran, so nothing failed.
    return 0 if code == 5 else code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
