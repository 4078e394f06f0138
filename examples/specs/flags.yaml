format: teamdfa-spec/1
name: two flags, the switch, the goal
description: >-
  Collect the red and the blue flag in any order, then press the switch and go
  through the door to the goal. If a flag is lost on the way to the switch, find
  both again. Never go through the door before the switch is pressed.
events: [Red, Blue, Switch, Door, Flag lost, No event]
sequence:
  - any_order:
      - {task: find red flag, until: Red, description: Search the west half for the red flag.}
      - {task: find blue flag, until: Blue, description: Search the east half for the blue flag.}
  - {task: go to switch, until: Switch, description: Bring both flags to the switch.}
  - {task: go through door, until: Door}
  - {task: go to goal, description: Drive every robot into the goal room.}
resets:
  - {on: Flag lost, from: [go to switch], to: find red flag + find blue flag}
mutex:
  - {forbid: Door, until: Switch}
