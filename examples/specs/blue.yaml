format: teamdfa-spec/1
name: retrieve the blue flag
description: Find the blue flag, bring it to the switch, then go to the goal.
events: [Blue, Switch, Flag lost, No event]
sequence:
  - {task: find blue flag, until: Blue, description: Search the arena for the blue flag.}
  - {task: go to switch, until: Switch, description: Carry the flag to the switch.}
  - {task: go to goal, description: Drive every robot into the goal room.}
resets:
  - {on: Flag lost, from: [go to switch], to: find blue flag}
