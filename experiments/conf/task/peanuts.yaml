# @package _global_
# Task peanuts: its name and the per-task defaults of the main job (command-line overrides still win).
task: peanuts
optim:
  # The pour starts from the carry pose over the opening: the Kabsch goal of C_sparse reached along
  # a geodesic tips the scoop in place. From `stay` 40 + 10 gradient steps left it 55 deg short of
  # the pouring tilt (measured on seed 0: 4 of 7 peanuts outside; with kabsch 1 of 7 outside).
  initial_guess: kabsch
  # One waypoint: the pour is the geodesic from the carry pose to the one optimised pose. The
  # keypoint costs judge only the final pose, so intermediate waypoints are free to wander with the
  # scoop full of loose peanuts (measured with 3 waypoints and a 5 cm lift pull: the scoop swung
  # 15 cm sideways and back, 2 of 7 peanuts flung out). Demonstration seed 0, executed on seeds 0-20:
  # 1 waypoint 19 / 21, 3 waypoints 17 / 21 (seed 0 among the failures; docs/history/results-2026-12-13-privileged.md).
  num_waypoints: 1
