# The Any2Policy paper's own layout (Sec. 3-4): 256-wide tokens, 8 heads, 4 policy blocks, a history-action
# token, one action per step, no goal readout. `any2policy train --config paper`; the library defaults are
# the recipe measured best here (any2policy/policy/configuration_any2policy.py).
policy:
  d_model: 256
  n_head: 8
  n_layer: 4
  video_frames: 4
  demo_frames: 8
  history_action: true
  chunk_size: 1
  image_grid_token: 0
  goal_token: false
  goal_token_teacher: 0.0
aux:
  goal_weight: 0.0
  goal_relabel: 0.0
  goal_context: []
