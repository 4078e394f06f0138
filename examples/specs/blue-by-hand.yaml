format: teamdfa-spec/1
name: retrieve the blue flag, written by hand
events: [Blue, Switch, Flag lost, No event]
initial: find
accepting: [goal, parked]
states:
  find:   {on: {Blue: carry}}
  carry:  {on: {Switch: goal}}
  goal:   {on: {No event: parked}}
  parked: {on: {No event: goal}}
