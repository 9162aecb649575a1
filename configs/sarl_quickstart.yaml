# A few-minute SARL run for `jaxnav quickstart` on a laptop CPU: CrowdNav circle crossing, SARL's recipe
# shortened (500 demonstrations, 1,000 RL episodes). Expect roughly 0.9 success, not the reproduction numbers
# (those need `jaxnav train sarl_crowdnav`).
name: sarl_quickstart
seed: 0
env:
  scenario: circle_crossing
  max_humans: 5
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
  episodes: 1000
  parallel_envs: 50
  updates_per_iteration: 200
  epsilon_decay: 800
  capacity: 50000
eval:
  val_episodes: 100
  val_interval: 500
  test_episodes: 500
checkpoint_interval: 5
