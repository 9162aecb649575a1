# The CPU curriculum (about 12 min on 2 cores; `jaxnav curriculum curriculum_cpu`): a generic stage trained long enough to navigate CrowdNav
# crossing with the Husky's lattice, then one site stage with all three tasks (send, summon, accompany).
name: curriculum_cpu
seed: 0
shift_episodes: 30
base:
  env:
    kinematics: unicycle
  planner:
    network: sarl
    candidates: lattice
    lookahead: privileged
    lattice_speeds: 4
    lattice_omegas: 5
    params: {clutter_margin: 0.05, worker_horizon: 1.0, worker_margin: 0.1}
  imitation:
    demonstrator: dwa
  rl:
    parallel_envs: 20
    updates_per_iteration: 50
    epsilon_start: 0.2
    epsilon_end: 0.05
    epsilon_decay: 300
    capacity: 50000
  kl: {weight: 1.0}
  eval: {val_episodes: 30, val_interval: 300, test_episodes: 100}
  checkpoint_interval: 5
stages:
  - name: generic
    overrides:
      env: {scenario: circle_crossing, max_workers: 5, params: {num_humans: 5, robot_radius: 0.6}}
      imitation: {episodes: 500, epochs: 20, parallel_envs: 250}
      rl: {episodes: 1000}
  - name: site
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: true, num_clutter_entities: 8, layout_pool: 16, tasks: [send, summon, accompany]}
        params:
          time_limit: 40.0
          layout: {area_size: [30.0, 22.0], bench_distance_min: 10.0, bench_distance_max: 14.0}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # fast / unseen approaches near workers cost reward (a deviation from the paper's reward: docs/differences.md)
      rl: {episodes: 600}
