# The paper's comparisons over five independently trained seeds in one program (`jaxnav sweep sweep_evidence`):
# every seed trains its own generic model (00_generic/seed_N, the vanilla SARL of that seed), then the full
# curriculum and one ablation per variant, all seeds x variants batched per stage. Each variant changes only the
# paths it names; the rest is curriculum_site as configured. Evaluate the models (runs/run_<index>, the variant
# and seed in results.json) with `jaxnav eval lab --vanilla ... --contextual ...` on the validation case set to
# choose, and on lab and holdout to report.
name: sweep_evidence
curriculum: curriculum_site
seeds: [0, 1, 2, 3, 4]
stage0: per_seed
method: variants
variants:
  contextual: {}  # the full curriculum: KL shift penalty and the site reward as configured
  no_kl: {kl.weight: 0.0}  # lambda = 0: no policy-shift penalty between stages
  # reward terms that are not in the paper, one at a time
  no_danger: {env.params.danger_penalty: 0.0}  # fast or unseen approaches near workers
  no_accompany_shaping: {env.params.accompany_reward: 0.0, env.params.accompany_failure_penalty: 0.0}
  no_clutter_penalty: {env.params.clutter_collision_penalty: 0.0}  # clutter contact ends the episode unpunished
select: success_rate
val_episodes: 500
test_episodes: 500
