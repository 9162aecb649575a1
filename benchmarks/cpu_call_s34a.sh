#!/usr/bin/env bash
# Session 34 (issue 6), first call: the numpy runtime on the device host's CPU (no GPU used), HEAD's code.
# Here first: `python -c "from export.artifact import random_artifact as r; r('.var/art/husky_lattice',
# candidate_set='husky_lattice'); r('.var/art/holonomic81', candidate_set='holonomic81')"` and
# `git rev-parse --short HEAD > .commit`; then run(carry=[".var/art", ".commit"]): `bash benchmarks/cpu_call_s34a.sh $OUT`.
export PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 JAXNAV_COMMIT=$(cat .commit)
out=${1:?usage: cpu_call_s34a.sh OUTDIR}
lscpu | grep -E "Model name|^CPU\(s\)|Flags" | cut -c1-400; uptime
python3 -c "import numpy; print('numpy', numpy.__version__)"
core=$(( $(nproc) - 1 ))
python3 benchmarks/profile_runtime.py .var/art/husky_lattice .var/art/holonomic81 --decisions 3000 --pin-core $core \
  --out $out/profile_head.json
for a in husky_lattice holonomic81; do
  python3 -m export.bench .var/art/$a --decisions 2560 --pin-core $core > $out/bench_${a}_head.json
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'p50 %.3f p90 %.3f p99 %.3f scene p99 %.3f' % (r['p50_ms'], r['p90_ms'], r['p99_ms'], r['scene_median_p99_ms']))" $out/bench_${a}_head.json $a
done
