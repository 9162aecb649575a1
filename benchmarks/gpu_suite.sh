#!/usr/bin/env bash
# Throughput suite for one GPU in one call: env stepping (CrowdNav, site) with the sparse
# linearProgram3 fallback against the dense baseline (JAXNAV_ORCA_DENSE_LP3=1), and planner decisions.
# Usage: benchmarks/gpu_suite.sh OUTDIR   (each part has its own timeout; JSON per part in OUTDIR)
set -u
out=${1:?usage: benchmarks/gpu_suite.sh OUTDIR}
mkdir -p "$out"
JAXNAV=${JAXNAV:-python3 -m jaxnav.cli}  # the console script, or the module where it is not installed
part() {  # part NAME SECONDS COMMAND...
  local name=$1 limit=$2; shift 2
  echo "=== $name"; local t0=$SECONDS
  timeout "$limit" "$@" 2>&1 | grep -v "^\s*$" | tail -12
  echo "--- $name: rc ${PIPESTATUS[0]}, $((SECONDS - t0)) s"
}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
part crowdnav_sparse 120 $JAXNAV bench env --batch-sizes 65536 262144 --steps 100 --repeats 3 --out "$out/env_crowdnav_sparse.json"
JAXNAV_ORCA_DENSE_LP3=1 part crowdnav_dense 90 $JAXNAV bench env --batch-sizes 65536 --steps 100 --repeats 3 --out "$out/env_crowdnav_dense.json"
part site_sparse 240 $JAXNAV bench env --scenario site --batch-sizes 4096 16384 65536 --steps 50 --repeats 2 --out "$out/env_site_sparse.json"
JAXNAV_ORCA_DENSE_LP3=1 part site_dense 120 $JAXNAV bench env --scenario site --batch-sizes 16384 --steps 50 --repeats 2 --out "$out/env_site_dense.json"
part policy 150 $JAXNAV bench policy --batch-sizes 65536 --variants holonomic81_privileged husky_lattice_constvel --dtypes float32 bfloat16 --inner 10 --out "$out/policy.json"
