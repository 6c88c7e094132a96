# The privileged goal-head row of the paper tables (benchmarks/paper_tables.py `goal-head`): the library's
# default recipe with its goal labelled by the simulator's target position (`init_positions.goal`, which no
# real rig records) instead of the hindsight points of the robot's own log. A labelled comparison row,
# never the default: `any2policy train --config privileged-goal`.
aux:
  goal_key: init_positions.goal
  goal_context: []
