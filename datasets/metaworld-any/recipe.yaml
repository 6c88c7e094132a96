# metaworld-any: the simulated multimodal teleop suite recorded by `any2policy record-sim`
# (docs/sim_suite.md). Topics -> LeRobot features, format: docs/contracts.md section 2.
name: metaworld-any
fps: 20                        # the control / camera rate of the recordings
robot_type: sawyer
time_base: header
max_stamp_skew_s: 0.5
episodes: {split: file, scene_id: episode.scene_id}   # one MCAP per episode; the reset it started from
timestamps: repair
# Meta-World's action (metaworld/sawyer_xyz_env.py set_xyz_action, step): written into meta/info.json
action_meaning: "dx, dy, dz: the hand's mocap target moved by 1 cm per unit (world frame, clipped to [-1, 1]) each
  control step; gripper: finger actuator command, +1 closes, -1 opens"
streams:
  /camera/scene/image_raw:   {feature: observation.images.scene, sync: nearest, tolerance_s: 0.025, required: true,
                              camera_info: /camera/scene/camera_info}
  /camera/scene/depth:       {feature: observation.images.scene_depth, sync: nearest, tolerance_s: 0.025,
                              camera_info: /camera/scene/camera_info}
  /camera/gripper/image_raw: {feature: observation.images.gripper, sync: nearest, tolerance_s: 0.025,
                              camera_info: /camera/gripper/camera_info}
  # observation.state [16] = 9 joint positions (100 Hz, interpolated onto the 20 Hz grid) + hand pose
  # (x, y, z, qx, qy, qz, qw); the same order as any2policy.envs.suite.STATE_NAMES.
  /joint_states:             {feature: observation.state, sync: interpolate, field: position,
                              joints: [right_j0, right_j1, right_j2, right_j3, right_j4, right_j5, right_j6,
                                       r_close, l_close]}
  /ee_pose:                  {feature: observation.state, sync: interpolate}
  # The operator's command [dx, dy, dz, gripper], stamped with the frame it was chosen from.
  /cmd:                      {feature: action, sync: hold, max_age_s: 0.1}
  /instruction:              {feature: instruction.text, sync: hold}
  /instruction_audio/audio:  {feature: instruction.audio}
pointcloud:
  from: observation.images.scene_depth
  rgb_from: observation.images.scene
  num_points: 1024
  # The reachable part of the table top and the air above it, in the world frame (table top at z = 0).
  crop: {min: [-0.4, 0.3, -0.01], max: [0.4, 1.0, 0.45]}
  frame: world
  # Scene camera (envs/suite.py SCENE_VIEWS["workspace"]) optical frame -> world; checked against the
  # simulator by tests/test_sim_env.py::test_recipe_extrinsics_match_the_scene_camera.
  extrinsics:
    - [-0.737154, 0.429447, -0.521708, 0.55]
    - [0.675725, 0.468487, -0.569136, 1.35]
    - [0.0, -0.772072, -0.635535, 0.75]
    - [0.0, 0.0, 0.0, 1.0]
  voxel_size: 0.005
instructions: tasks.yaml
