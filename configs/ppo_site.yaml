# PPO baseline on the construction site through the Brax adapter (training/ppo.py).
# The lead's GPU run: python -m training.ppo --config configs/ppo_site.yaml --out runs/ppo_site
env:
  scenario: site            # site | crowdnav (CrowdNav circle crossing with the unicycle robot)
  max_workers: 4
  num_workers: 3
  num_clutter_entities: 8
  sensing: true
  pool_size: 64             # pre-generated feasible layouts (reset draws one per episode)
  time_limit: 60.0
  progress_reward: 0.1      # potential-based progress shaping per metre (0 = the env's reward only)
  tasks: [send, summon, accompany]
  local_goal_lookahead: 3.0 # m: the policy sees the local goal of the site's global plan (0 = the task's goal)
ppo:
  num_timesteps: 50_000_000
  num_envs: 2048
  episode_length: 237       # = the env's own timeout at time_limit 60 s, dt 0.25 s (training/ppo.py checks)
  unroll_length: 20
  batch_size: 1024
  num_minibatches: 16
  num_updates_per_batch: 4
  learning_rate: 3.0e-4
  entropy_cost: 1.0e-3
  discounting: 0.99
  gae_lambda: 0.95
  clipping_epsilon: 0.2
  max_grad_norm: 1.0
  normalize_observations: true
  reward_scaling: 1.0
  num_evals: 10
  num_eval_envs: 256
  policy_hidden: [256, 256]
  value_hidden: [256, 256]
seed: 0
