# 64 runs of curriculum_site's fine-tuning stages in one batch: KL weight x final-stage collision
# penalty x learning rate, times 4 seeds, from one shared generic model (pretrained, or stage 0 trained once).
name: sweep_site
curriculum: curriculum_site
seeds: [0, 1, 2, 3]
method: grid
axes:
  kl.weight: [0.0, 0.5, 2.0, 8.0]
  stages.safety.env.params.collision_penalty: [-0.25, -0.5]
  rl.learning_rate: [0.001, 0.002]
select: success_rate  # picks best/ on the final stage's validation episodes (val_episodes)
test_episodes: 100  # reported for every run, never selected on; val_episodes defaults to it
