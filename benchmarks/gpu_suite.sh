#!/usr/bin/env bash
# GPU measurements for one device call, each part with its own timeout and JSON (or run dir) in OUTDIR.
# Usage: benchmarks/gpu_suite.sh OUTDIR [PART ...]   (no PART: the throughput parts below, in order)
#   crowdnav     CrowdNav env, sparse linearProgram3 fallback, then the dense baseline (JAXNAV_ORCA_DENSE_LP3=1)
#   site         site env (4 workers, 64 clutter slots, sensing), sparse then dense
#   site_loops   site env with ORCA's linear-program loops rolled (JAXNAV_ORCA_UNROLL=0) against unrolled
#   policy       planner decisions/s (holonomic 81 privileged, Husky lattice): the XLA network in fp32 and bf16,
#                then bf16 with the xla value backend against wgmma (jaxnav/value_backends/wgmma.py; Hopper GPUs only)
#   ppo          Brax PPO on the site (configs/ppo_site.yaml), its run directory in OUTDIR/ppo_site
#   lab          the full lab benchmark, cold then on the warm compile cache (LAB_ARGS: extra `jaxnav eval lab`
#                arguments, e.g. --vanilla RUN)
#   train        env steps/s inside site training against `bench env` at the same batch
#                (benchmarks/bench_train_throughput.py), then `jaxnav sweep sweep_seeds` (five seeds of curriculum_site)
#                into OUTDIR/sweep_seeds for SWEEP_SECONDS, archived as OUTDIR/sweep_seeds.tgz; a sweep cut there
#                resumes in the next call with SWEEP_ARGS=--resume and the archive unpacked into OUTDIR
# Timeouts per part can be scaled with SCALE (e.g. SCALE=2). JAXNAV and PPO name the commands (default: the
# modules through python3); tests/test_benchmarks.py points them at a recorder to check every command's arguments.
# Set JAXNAV_COMMIT=<hash> where the checkout's git metadata is not the tree's (results record it as the commit).
set -u
out=${1:?usage: benchmarks/gpu_suite.sh OUTDIR [PART ...]}
shift
mkdir -p "$out"
JAXNAV=${JAXNAV:-python3 -m jaxnav.cli}  # the console script, or the module where it is not installed
PPO=${PPO:-python3 -m training.ppo}
TRAIN_THROUGHPUT=${TRAIN_THROUGHPUT:-python3 benchmarks/bench_train_throughput.py}
SCALE=${SCALE:-1}
part() {  # part NAME SECONDS COMMAND...
  local name=$1 limit=$(( $2 * SCALE )); shift 2
  echo "=== $name"; local t0=$SECONDS
  timeout "$limit" "$@" 2>&1 | grep -v "^\s*$" | tail -14
  echo "--- $name: rc ${PIPESTATUS[0]}, $((SECONDS - t0)) s"
}
run_part() {
  case $1 in
    crowdnav)
      part crowdnav_sparse 120 $JAXNAV bench env --batch-sizes 65536 262144 --steps 100 --repeats 3 --out "$out/env_crowdnav_sparse.json"
      JAXNAV_ORCA_DENSE_LP3=1 part crowdnav_dense 90 $JAXNAV bench env --batch-sizes 65536 --steps 100 --repeats 3 --out "$out/env_crowdnav_dense.json" ;;
    site)
      part site_sparse 240 $JAXNAV bench env --scenario site --batch-sizes 4096 16384 --steps 50 --repeats 2 --out "$out/env_site_sparse.json"
      JAXNAV_ORCA_DENSE_LP3=1 part site_dense 120 $JAXNAV bench env --scenario site --batch-sizes 16384 --steps 50 --repeats 2 --out "$out/env_site_dense.json" ;;
    site_loops)
      JAXNAV_ORCA_UNROLL=0 part site_rolled 200 $JAXNAV bench env --scenario site --batch-sizes 16384 65536 --steps 50 --repeats 2 --out "$out/env_site_rolled.json"
      JAXNAV_ORCA_UNROLL=1 part site_unrolled 150 $JAXNAV bench env --scenario site --batch-sizes 65536 --steps 50 --repeats 2 --out "$out/env_site_unrolled.json" ;;
    policy)
      part policy 150 $JAXNAV bench policy --batch-sizes 65536 --variants holonomic81_privileged husky_lattice_constvel --dtypes float32 bfloat16 --inner 10 --out "$out/policy.json"
      part policy_backends 200 $JAXNAV bench policy --batch-sizes 65536 --variants holonomic81_privileged husky_lattice_constvel --dtypes bfloat16 --value-backends xla wgmma --inner 10 --out "$out/policy_backends.json" ;;
    ppo)
      part ppo ${PPO_SECONDS:-420} $PPO --config configs/ppo_site.yaml --out "$out/ppo_site" ${PPO_ARGS:-} ;;
    lab)  # cold (empty compile cache), then warm (the cache the first run filled)
      export JAXNAV_COMPILE_CACHE=${JAXNAV_COMPILE_CACHE:-/tmp/jaxnav_xla_suite}
      part lab_cold ${LAB_SECONDS:-300} $JAXNAV eval lab --seeds 100 --out "$out/lab_cold.json" ${LAB_ARGS:-}
      part lab_warm ${LAB_SECONDS:-300} $JAXNAV eval lab --seeds 100 --out "$out/lab_warm.json" ${LAB_ARGS:-} ;;
    train)
      part train_throughput ${THROUGHPUT_SECONDS:-300} $TRAIN_THROUGHPUT curriculum_site --stage sensing --batch-sizes 1024 4096 --iterations 3 --json "$out/train_throughput.json"
      part sweep_seeds ${SWEEP_SECONDS:-540} $JAXNAV sweep sweep_seeds --out "$out/sweep_seeds" --quiet ${SWEEP_ARGS:-}
      # the sweep's folders are deeper than a device call brings back: one archive of them
      if [ -d "$out/sweep_seeds" ]; then tar czf "$out/sweep_seeds.tgz" -C "$out" sweep_seeds; fi ;;
    *) echo "unknown part $1" >&2; return 2 ;;
  esac
}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
parts=("$@")
[ ${#parts[@]} -eq 0 ] && parts=(crowdnav site policy)
for p in "${parts[@]}"; do run_part "$p"; done
