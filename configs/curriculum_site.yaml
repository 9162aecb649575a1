# The paper's contextual curriculum on the construction site: a generic crowd model for the Husky
# (CrowdNav circle crossing, unicycle (v, omega) lattice behind the DWA mask) aligned step by step to the site,
# each stage with the policy-shift penalty r - kl.weight * KL(P_previous || P); from the carpentry stage on, the
# site reward charges fast or unseen approaches near workers (danger_penalty). Sized for one GPU (`jaxnav
# curriculum curriculum_site`; five seeds in one program: `jaxnav sweep sweep_seeds`); `curriculum_quick` is the
# laptop version. Every stage trains and is tested with the rover's lookahead (constant velocity from the
# sensed, tracked workers), by the parallel learner: 1,024 continuing envs, TD(lambda) targets, Adam
# (training/trainer.py; its departures from CrowdNav's recipe are in docs/differences.md).
name: curriculum_site
seed: 0
shift_episodes: 100
base:
  env:
    kinematics: unicycle
  planner:
    network: sarl
    candidates: lattice
    lookahead: constant_velocity
    lattice_speeds: 8
    lattice_omegas: 10
    params: {clutter_margin: 0.05, worker_horizon: 1.0, worker_margin: 0.1}
  imitation:
    demonstrator: dwa
  rl:
    algorithm: parallel
    parallel_envs: 1024
    rollout_steps: 32
    td_lambda: 0.9
    updates_per_iteration: 128
    batch_size: 1024
    optimizer: adam
    learning_rate: 0.0005
    epsilon_start: 0.2
    epsilon_end: 0.05
    epsilon_decay: 20000
    capacity: 262144
    env_steps: 4000000
  kl: {weight: 1.0, mode: shift, floor: 0.05}
  eval: {val_episodes: 200, val_interval: 2000000, test_episodes: 500}
  checkpoint_interval: 20
stages:
  - name: generic  # CrowdNav crossing: 5 ORCA humans, the Husky's disc and limits
    overrides:
      env: {scenario: circle_crossing, max_workers: 5, params: {num_humans: 5, robot_radius: 0.6}}
      imitation: {episodes: 1000, epochs: 30, parallel_envs: 500}
      rl: {env_steps: 8000000, learning_rate: 0.001, epsilon_start: 0.5, epsilon_decay: 60000}
  - name: clutter  # a small site: clutter, walls, bench; two workers walking between zones; perfect sensing
    overrides:
      env:
        scenario: site
        max_workers: 2
        site: {sensing: false, tasks: [send, summon], layout_pool: 32}
        params:
          time_limit: 40.0
          layout: {area_size: [25.0, 20.0], bench_distance_min: 8.0, bench_distance_max: 10.0, num_tall: 12, num_low: 12}
          workers: {num_workers: 2, behavior_weights: [0.0, 0.0, 0.0, 0.0, 1.0]}
  - name: carpentry  # the carpentry behaviours: stop-and-go, pacing, tool retrieval, lifting, zone walks; accompany
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: false, layout_pool: 32}
        params:
          time_limit: 50.0
          layout: {area_size: [35.0, 25.0], bench_distance_min: 10.0, bench_distance_max: 14.0}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # the construction reward: fast / unseen approaches near workers cost
  - name: sensing  # two side cameras: limited field of view, noise, dropouts, latency, pose drift
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: true, layout_pool: 32}
        params:
          time_limit: 50.0
          layout: {area_size: [35.0, 25.0], bench_distance_min: 10.0, bench_distance_max: 14.0}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # the construction reward: fast / unseen approaches near workers cost
  - name: safety  # the full site, higher collision penalties, more noise
    overrides:
      env:
        scenario: site
        max_workers: 3
        site: {sensing: true, layout_pool: 32}
        params:
          collision_penalty: -0.5
          clutter_collision_penalty: -0.5
          sensor: {position_noise_std: 0.1, velocity_noise_std: 0.2}
          workers: {num_workers: 3}
          danger_penalty: 3.0  # the construction reward: fast / unseen approaches near workers cost
