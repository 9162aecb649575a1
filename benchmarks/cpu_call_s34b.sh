#!/usr/bin/env bash
# Session 34 (issue 6): the numpy runtime on the device host's CPU (no GPU used), this tree against 3a1f788 (the
# session's start). Here first: `python -c "from export.artifact import random_artifact as r; r('.var/art/husky_lattice',
# candidate_set='husky_lattice'); r('.var/art/holonomic81', candidate_set='holonomic81')"`; `rm -rf .t_base; mkdir -p .t_base/benchmarks;
# git archive 3a1f788 export | tar -x -C .t_base; cp benchmarks/profile_runtime.py .t_base/benchmarks/`;
# `git rev-parse --short HEAD > .commit`; then run(carry=[".var/art", ".t_base", ".commit"]):
# `bash benchmarks/cpu_call_s34b.sh $OUT` (~4 min).
export PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 JAXNAV_COMMIT=$(cat .commit)
out=${1:?usage: cpu_call_s34b.sh OUTDIR}
lscpu | grep -E "Model name|^CPU\(s\)|Flags" | cut -c1-300; uptime
python3 -c "import numpy; print('numpy', numpy.__version__)"
core=$(( $(nproc) - 1 ))
arts=".var/art/husky_lattice .var/art/holonomic81"
echo "=== A/B in one process (base 3a1f788, new $JAXNAV_COMMIT), core $core"
python3 benchmarks/ab_runtime.py .t_base $arts --decisions 4000 --pin-core $core --out $out/ab.json
echo "=== per part, new"; python3 benchmarks/profile_runtime.py $arts --decisions 3000 --pin-core $core --out $out/profile_new.json
echo "=== per part, base"; python3 .t_base/benchmarks/profile_runtime.py $arts --decisions 3000 --pin-core $core --out $out/profile_base.json
echo "=== export.bench (jaxnav bench runtime's worker), new"
for a in husky_lattice holonomic81; do
  python3 -m export.bench .var/art/$a --decisions 2560 --pin-core $core > $out/bench_$a.json
  python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'p50 %.3f p90 %.3f p99 %.3f scene p99 %.3f' % (r['p50_ms'], r['p90_ms'], r['p99_ms'], r['scene_median_p99_ms']))" $out/bench_$a.json $a
done
