"""Specify two sub-tasks, compose them, and diff the result against another spec.

Run: .venv/bin/python examples/01_specify_compose_diff.py   (needs only numpy + PyYAML)
"""

from teamdfa.automata import compose, explain, find_counterexample, is_subset, loads_spec, minimize

# A spec is YAML (or JSON) that a person or a language model writes. The `sequence` sugar
# lists sub-tasks, each ended by an event; the last one is the final (accepting) state.
# Events a state does not list keep it where it is (a self-loop).
blue = loads_spec("""
format: teamdfa-spec/1
name: find the blue flag
events: [Blue, Red, No event]
sequence:
  - {task: find blue flag, until: Blue}
  - {task: blue found}
""")
red = loads_spec("""
format: teamdfa-spec/1
name: find the red flag
events: [Blue, Red, No event]
sequence:
  - {task: find red flag, until: Red}
  - {task: red found}
""")

# Parallel composition: both sub-tasks run at once, and the team is done when both are.
# States are pairs of the parts' states; minimize merges states with the same future.
both = minimize(compose(blue, red))
print(f"blue: {blue.n_states} states, red: {red.n_states}, composed + minimized: {both.n_states}")
for state in both.states:
    print("  state", state)

# Another spec of the "same" task, as a user might write it: blue first, then red.
in_order = loads_spec("""
format: teamdfa-spec/1
name: blue then red
events: [Blue, Red, No event]
sequence:
  - {task: find blue flag, until: Blue}
  - {task: find red flag, until: Red}
  - {task: both found}
""")

# Diff: the shortest word that one accepts and the other does not, replayed on both.
word = find_counterexample(both, in_order)
print("\nshortest distinguishing word:", word)
print(explain(both, in_order, word).format(names=("composed", "in order")))

# Inclusion: every run that finishes "in order" also finishes the composed task, not vice versa.
print("\nin_order is a special case of the composed task:", is_subset(in_order, both))
print("the composed task is a special case of in_order:", is_subset(both, in_order))
