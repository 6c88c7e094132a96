# metaworld-any: instructions per task (format: docs/dataset_layout.md, owned by any2policy.data.instructions).
# k = 5 hand-written paraphrases per task, each naming the task's object (multi-goal families name the
# target's colour and shape). Index 4 (and the second voice) is held out: only test episodes and the
# evaluation use it. Goal images / demo videos come from the first 5 episodes of each task (frame: last).
voices: [en-us, en-gb+f3]
tasks:
  reach:
    texts:
      - reach to the red goal marker
      - move the gripper to the red marker
      - put the gripper on the red goal marker
      - go to the red marker in the air
      - touch the red goal marker with the gripper
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  push:
    texts:
      - push the puck to the green goal marker
      - slide the puck over to the green marker
      - push the red puck onto the green goal marker
      - move the puck to the green marker by pushing it
      - shove the puck to the green goal marker
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  pick-place:
    texts:
      - pick up the puck and place it at the blue goal marker
      - grasp the puck and put it on the blue marker
      - lift the puck to the blue goal marker
      - take the puck and move it to the blue marker
      - pick the red puck and place it at the blue goal marker
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  door-open:
    texts:
      - open the door
      - pull the door open
      - swing the door open by its handle
      - grab the door handle and open the door
      - open the door all the way
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  drawer-open:
    texts:
      - open the drawer
      - pull the drawer open
      - slide the drawer out by its handle
      - grab the drawer handle and pull it out
      - open the drawer all the way
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  drawer-close:
    texts:
      - close the drawer
      - push the drawer shut
      - slide the drawer closed
      - push the open drawer back in
      - shut the drawer
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  button-press-topdown:
    texts:
      - press the button from the top
      - push the button down
      - press down on the red button
      - push the button on the box down from above
      - press the button
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  peg-insert-side:
    texts:
      - insert the peg into the hole
      - put the peg into the hole in the box
      - pick up the peg and push it into the hole
      - slide the peg sideways into the hole
      - grasp the peg and insert it into the box
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  window-open:
    texts:
      - open the window
      - slide the window open
      - push the window sideways to open it
      - slide the window handle to open the window
      - open the sliding window
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  window-close:
    texts:
      - close the window
      - slide the window shut
      - push the window sideways to close it
      - slide the window handle to close the window
      - shut the sliding window
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  reach-yellow:
    texts:
      - reach to the yellow ball
      - move the gripper to the yellow ball
      - go to the yellow ball
      - put the gripper on the yellow ball
      - touch the yellow ball with the gripper
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  reach-blue:
    texts:
      - reach to the blue cube
      - move the gripper to the blue cube
      - go to the blue cube
      - put the gripper on the blue cube
      - touch the blue cube with the gripper
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  reach-green:
    texts:
      - reach to the green cylinder
      - move the gripper to the green cylinder
      - go to the green cylinder
      - put the gripper on the green cylinder
      - touch the green cylinder with the gripper
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  push-yellow:
    texts:
      - push the puck onto the yellow disc
      - slide the puck to the yellow disc
      - push the puck to the yellow disc on the table
      - move the puck onto the yellow disc by pushing it
      - shove the puck onto the yellow disc
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  push-blue:
    texts:
      - push the puck onto the blue square
      - slide the puck to the blue square
      - push the puck to the blue square on the table
      - move the puck onto the blue square by pushing it
      - shove the puck onto the blue square
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  push-green:
    texts:
      - push the puck onto the green diamond
      - slide the puck to the green diamond
      - push the puck to the green diamond on the table
      - move the puck onto the green diamond by pushing it
      - shove the puck onto the green diamond
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  pick-place-yellow:
    texts:
      - pick up the puck and place it at the yellow ball
      - grasp the puck and put it on the yellow ball
      - lift the puck to the yellow ball
      - take the puck and move it to the yellow ball
      - carry the puck to the yellow ball
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  pick-place-blue:
    texts:
      - pick up the puck and place it at the blue cube
      - grasp the puck and put it on the blue cube
      - lift the puck to the blue cube
      - take the puck and move it to the blue cube
      - carry the puck to the blue cube
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
  pick-place-green:
    texts:
      - pick up the puck and place it at the green cylinder
      - grasp the puck and put it on the green cylinder
      - lift the puck to the green cylinder
      - take the puck and move it to the green cylinder
      - carry the puck to the green cylinder
    goal_images: {episodes: [0, 1, 2, 3, 4], frame: last}
    demo_videos: {episodes: [0, 1, 2, 3, 4], camera: observation.images.scene, max_frames: 64}
    held_out: {texts: [4], voices: [en-gb+f3], goal_images: [4], demo_videos: [4]}
