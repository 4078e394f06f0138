"""``teamdfa show | minimize | product | diff | dot``: in-process ``main`` plus one subprocess."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from teamdfa.automata.dfa import DFA
from teamdfa.automata.io import from_json, to_json
from teamdfa.automata.search import equivalent
from teamdfa.automata.spec import load_spec, load_task_spec, loads_spec
from teamdfa.verify.cli import main

BLUE = """\
format: teamdfa-spec/1
name: retrieve the blue flag
description: Find the blue flag, bring it to the switch, then go to the goal.
events: [Blue, Switch, Flag lost, No event]
sequence:
  - {task: find blue flag, until: Blue, description: Search the arena for the blue flag.}
  - {task: go to switch, until: Switch}
  - {task: go to goal}
resets:
  - {on: Flag lost, from: [go to switch], to: find blue flag}
"""

# The same task without the reset, with redundant states (two copies of the goal).
PLAIN = """\
format: teamdfa-spec/1
events: [Blue, Switch, Flag lost, No event]
initial: find
accepting: [goal, goal2]
states:
  find: {on: {Blue: carry}}
  carry: {on: {Switch: goal}}
  goal: {on: {Blue: goal2}}
  goal2: {on: {Blue: goal}}
"""


@pytest.fixture
def files(tmp_path):
    (tmp_path / "blue.yaml").write_text(BLUE)
    (tmp_path / "plain.yaml").write_text(PLAIN)
    (tmp_path / "blue.dfa.json").write_text(to_json(loads_spec(BLUE)))
    (tmp_path / "broken.yaml").write_text(BLUE.replace("until: Switch", "until: Swtich"))
    return tmp_path


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err, *needles):
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("teamdfa: error: ")
    for needle in needles:
        assert needle in lines[0]


# ------------------------------------------------------------------------------------ show
def test_show(files, capsys):
    code, out, err = run(capsys, "show", files / "blue.yaml")
    assert code == 0 and err == ""
    assert "retrieve the blue flag" in out
    assert "3 states, 4 events; initial: find blue flag; accepting: go to goal" in out
    assert "minimal: yes (language), yes (labels)" in out
    assert "->  find blue flag  go to switch" in out
    assert "Search the arena for the blue flag." in out


def test_show_json_and_dfa_json_input(files, capsys):
    code, out, _ = run(capsys, "show", files / "plain.yaml", "--json")
    data = json.loads(out)
    assert code == 0
    assert data["states"] == ["find", "carry", "goal", "goal2"]
    assert data["minimal"] == {"language": False, "labels": True}  # goal2 has its own label
    assert data["spec"]["states"]["find"]["on"] == {"Blue": "carry"}
    code, out, _ = run(capsys, "show", files / "blue.dfa.json", "--json")
    assert code == 0 and json.loads(out)["table"] == loads_spec(BLUE).table.tolist()


def test_show_bad_input(files, capsys):
    code, out, err = run(capsys, "show", files / "broken.yaml")
    assert code == 2 and out == ""
    one_error_line(err, "broken.yaml:7:", "unknown event 'Swtich'")
    code, _, err = run(capsys, "show", files / "missing.yaml")
    assert code == 2
    one_error_line(err, "missing.yaml")
    (files / "bad.dfa.json").write_text('{"teamdfa": "dfa", "version": 7}')
    code, _, err = run(capsys, "show", files / "bad.dfa.json")
    assert code == 2
    one_error_line(err, "bad.dfa.json")
    code, _, err = run(capsys, "show", files)  # a directory
    assert code == 2
    one_error_line(err, "directory")


def test_usage_error_is_exit_2(capsys):
    code, _, err = run(capsys, "show")
    assert code == 2 and "usage" in err


# -------------------------------------------------------------------------------- minimize
def test_minimize_writes_specs_and_dfa_json(files, capsys):
    out_yaml, out_json, out_dfa = files / "m.yaml", files / "m.json", files / "m.dfa.json"
    code, out, _ = run(capsys, "minimize", files / "plain.yaml", "-o", out_yaml)
    assert code == 0 and "minimized (language): 4 -> 3 states" in out and "wrote" in out
    small = load_spec(out_yaml)
    assert small.n_states == 3 and equivalent(small, load_spec(files / "plain.yaml"))
    assert run(capsys, "minimize", files / "plain.yaml", "-o", out_json)[0] == 0
    assert json.loads(out_json.read_text())["format"] == "teamdfa-spec/1"
    assert load_spec(out_json) == small
    assert run(capsys, "minimize", files / "plain.yaml", "-o", out_dfa, "--to", "dfa")[0] == 0
    assert from_json(out_dfa.read_text()) == small


def test_minimize_to_stdout_json_and_by_labels(files, capsys):
    code, out, _ = run(capsys, "minimize", files / "blue.yaml", "-o", "-")
    assert code == 0 and loads_spec(out) == loads_spec(BLUE)
    assert "Search the arena" in out  # descriptions survive
    code, out, _ = run(capsys, "minimize", files / "plain.yaml", "--by", "labels", "--json")
    data = json.loads(out)
    assert code == 0 and data["n_states_before"] == 4 and data["n_states_after"] == 4
    assert data["by"] == "labels" and data["output"] is None


# --------------------------------------------------------------------------------- product
@pytest.mark.parametrize("accept", ["and", "or", "xor", "diff"])
def test_product(files, capsys, accept):
    out_file = files / f"p-{accept}.yaml"
    code, out, _ = run(
        capsys,
        "product",
        files / "blue.yaml",
        files / "plain.yaml",
        "--accept",
        accept,
        "-o",
        out_file,
    )
    assert code == 0 and f"product ({accept})" in out
    p = load_spec(out_file)
    a, b = loads_spec(BLUE), loads_spec(PLAIN)
    for word in [
        [],
        ["Blue", "Switch"],
        ["Blue", "Flag lost", "Switch"],
        ["Blue", "Switch", "Blue"],
        ["Switch"],
        ["Blue", "Flag lost", "Blue", "Switch"],
    ]:
        x, y = a.accepts(word), b.accepts(word)
        expected = {"and": x and y, "or": x or y, "xor": x != y, "diff": x and not y}[accept]
        assert p.accepts(word) == expected
    assert isinstance(p.states[0], tuple)  # tuple names survive the spec file


def test_product_json(files, capsys):
    code, out, _ = run(capsys, "product", files / "blue.yaml", files / "blue.dfa.json", "--json")
    data = json.loads(out)
    assert code == 0 and data["accept"] == "and"
    assert data["states"][0] == ["find blue flag", "find blue flag"]


# ------------------------------------------------------------------------------------ diff
def test_diff_equivalent_is_exit_0(files, capsys):
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "blue.dfa.json")
    assert code == 0 and "are equivalent (language)" in out
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "blue.yaml", "--json")
    assert code == 0 and json.loads(out) == {
        "equivalent": True,
        "by": "language",
        "word": None,
        "events_only_in_a": [],
        "events_only_in_b": [],
    }


def test_diff_prints_word_and_traces(files, capsys):
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "plain.yaml")
    assert code == 1
    assert "shortest distinguishing word (3 events): Blue, Flag lost, Switch" in out
    assert "rejects: find blue flag --Blue--> go to switch --Flag lost--> find blue flag" in out
    assert "accepts: find --Blue--> carry --Flag lost--> carry --Switch--> goal" in out
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "plain.yaml", "--json")
    data = json.loads(out)
    assert code == 1 and data["word"] == ["Blue", "Flag lost", "Switch"]
    assert data["a"]["accepts"] is False and data["b"]["accepts"] is True
    assert data["b"]["states"] == ["find", "carry", "carry", "goal"]
    a, b = loads_spec(BLUE), loads_spec(PLAIN)
    assert a.accepts(data["word"]) != b.accepts(data["word"])


def test_diff_labels(files, capsys):
    relabelled = BLUE.replace(
        "{task: go to switch, until: Switch}",
        "{task: carry flag, state: go to switch, until: Switch}",
    )
    (files / "relabelled.yaml").write_text(relabelled)
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "relabelled.yaml")
    assert code == 0  # same language
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "relabelled.yaml", "--labels")
    assert code == 1
    assert "shortest distinguishing word (1 events): Blue" in out
    assert "find blue flag > go to switch" in out and "find blue flag > carry flag" in out
    code, out, _ = run(
        capsys, "diff", files / "blue.yaml", files / "relabelled.yaml", "--labels", "--json"
    )
    data = json.loads(out)
    assert data["by"] == "labels" and data["first_difference"] == 1
    assert data["b"]["labels"] == ["find blue flag", "carry flag"]


def test_diff_bad_input_is_exit_2(files, capsys):
    code, out, err = run(capsys, "diff", files / "blue.yaml", files / "broken.yaml")
    assert code == 2 and out == ""
    one_error_line(err, "broken.yaml:7", "Swtich")


def test_diff_different_alphabets(files, capsys):
    (files / "red.yaml").write_text("events: [Red]\nsequence:\n  - {task: find, until: Red}\n")
    code, out, _ = run(capsys, "diff", files / "blue.yaml", files / "red.yaml")
    assert code == 1 and "events only in" in out


# ------------------------------------------------------------------------------------- dot
def test_dot(files, capsys):
    code, out, _ = run(capsys, "dot", files / "blue.yaml")
    assert code == 0 and out.startswith("digraph") and "find blue flag" in out
    code, out, _ = run(capsys, "dot", files / "blue.yaml", "--json")
    assert code == 0 and json.loads(out)["dot"].startswith("digraph")
    code, out, _ = run(capsys, "dot", files / "blue.yaml", "-o", files / "blue.dot")
    assert code == 0 and (files / "blue.dot").read_text().startswith("digraph")


def test_dot_png(files, capsys, monkeypatch):
    png = files / "blue.png"
    if shutil.which("dot"):
        code, _, _ = run(capsys, "dot", files / "blue.yaml", "--png", png)
        assert code == 0 and png.read_bytes().startswith(b"\x89PNG")
    monkeypatch.setenv("PATH", str(files))  # no Graphviz here
    code, _, err = run(capsys, "dot", files / "blue.yaml", "--png", png)
    assert code == 2
    one_error_line(err, "Graphviz", "--png")


# ------------------------------------------------------------------------------ read paths
def test_sugar_spec_from_cli_keeps_descriptions(files, capsys):
    code, _, _ = run(capsys, "minimize", files / "blue.yaml", "-o", files / "m.yaml")
    assert code == 0
    spec = load_task_spec(files / "m.yaml")
    assert spec.name == "retrieve the blue flag"
    assert spec.descriptions == {"find blue flag": "Search the arena for the blue flag."}
    assert isinstance(spec.dfa, DFA)


# ------------------------------------------------------------------------------ subprocess
def _console_script() -> str | None:
    here = Path(sys.executable).parent / ("teamdfa.exe" if os.name == "nt" else "teamdfa")
    return str(here) if here.exists() else shutil.which("teamdfa")


def test_console_script_smoke(files):
    exe = _console_script()
    if exe is None:
        pytest.skip("the teamdfa console script is not installed")
    done = subprocess.run(
        [exe, "diff", str(files / "blue.yaml"), str(files / "plain.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 1, done.stderr
    assert "Blue, Flag lost, Switch" in done.stdout
    done = subprocess.run(
        [exe, "show", str(files / "broken.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith("teamdfa: error: ") and len(done.stderr.splitlines()) == 1
