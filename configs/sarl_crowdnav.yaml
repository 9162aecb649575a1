# SARL on CrowdNav circle crossing (5 ORCA humans, invisible holonomic robot), CrowdNav's recipe
# (IL from ORCA with safety space 0.15, then deep V-learning with epsilon 0.5 -> 0.1 over 4000 episodes,
# 10000 RL episodes, target net every 50 episodes, 100k FIFO memory, SGD with momentum 0.9), played
# 50 episodes at a time with 500 minibatch updates per 50 episodes (CrowdNav: 100 updates per episode).
name: sarl_crowdnav
seed: 0
env:
  scenario: circle_crossing
  max_workers: 5
  kinematics: holonomic
  params:
    num_humans: 5
    time_step: 0.25
    time_limit: 25.0
    circle_radius: 4.0
planner:
  network: sarl
  candidates: crowdnav
  lookahead: privileged
  params:
    gamma: 0.9
imitation:
  episodes: 3000
  safety_space: 0.15
  epochs: 50
  batch_size: 100
  learning_rate: 0.01
  optimizer: sgd
  momentum: 0.9
  parallel_envs: 500
rl:
  episodes: 10000
  parallel_envs: 50
  updates_per_iteration: 500
  batch_size: 100
  learning_rate: 0.001
  optimizer: sgd
  momentum: 0.9
  epsilon_start: 0.5
  epsilon_end: 0.1
  epsilon_decay: 4000
  target_update_interval: 50
  capacity: 100000
eval:
  val_episodes: 100
  val_interval: 1000
  test_episodes: 500
checkpoint_interval: 20
