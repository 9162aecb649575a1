# A few-minute SARL run for `jaxnav quickstart` on a laptop CPU: CrowdNav circle crossing, SARL's recipe
# shortened (500 demonstrations, 500 RL episodes with a low epsilon 0.2 -> 0.05). Measured on the 2-core dev CPU:
# 0.85 success, 0.00 collision, 0.15 timeout on 500 test episodes in ~4.5 min of training. CrowdNav's schedule
# (epsilon 0.5) first makes the robot hesitant and needs ~4,000 episodes to recover; the reproduction numbers need
# `jaxnav train sarl_crowdnav`.
name: sarl_quickstart
seed: 0
env:
  scenario: circle_crossing
  max_workers: 5
  kinematics: holonomic
  params:
    num_humans: 5
planner:
  network: sarl
  lookahead: privileged
imitation:
  episodes: 500
  epochs: 20
  parallel_envs: 250
rl:
  episodes: 500
  parallel_envs: 50
  updates_per_iteration: 200
  epsilon_start: 0.2
  epsilon_end: 0.05
  epsilon_decay: 400
  capacity: 50000
eval:
  val_episodes: 100
  val_interval: 500
  test_episodes: 500
checkpoint_interval: 5
