#!/usr/bin/env bash
# Session 35 (issue 6): the numpy runtime on the device host's CPU (no GPU used). Which OpenBLAS kernel numpy
# picks there and what the network's products cost under each core type numpy's OpenBLAS can be told to use
# (OPENBLAS_CORETYPE); this tree's default (only admissible candidates valued) against --score-all; and an
# in-process A/B against the session's start. Here first: `python -c "from export.artifact import random_artifact
# as r; r('.var/art/husky_lattice', candidate_set='husky_lattice'); r('.var/art/holonomic81',
# candidate_set='holonomic81')"`; `rm -rf .t_head; mkdir -p .t_head; git archive b6b556c export | tar -x -C .t_head`;
# `git rev-parse --short HEAD > .commit`; then run(carry=[".var/art", ".t_head", ".commit"]):
# `bash benchmarks/cpu_call_s35.sh $OUT` (~6 min).
export PYTHONUNBUFFERED=1 OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 JAXNAV_COMMIT=$(cat .commit)
out=${1:?usage: cpu_call_s35.sh OUTDIR}
lscpu | grep -E "Model name|^CPU\(s\)|MHz|Flags" | cut -c1-400; uptime
python3 -c "import numpy; print('numpy', numpy.__version__); numpy.show_config()" 2>&1 | grep -iE "numpy|openblas|version|name" | head -12
OPENBLAS_VERBOSE=2 python3 -c "import numpy; numpy.ones((64, 64), numpy.float32) @ numpy.ones((64, 64), numpy.float32)" 2>&1 | head -3
core=$(( $(nproc) - 1 ))
arts=".var/art/husky_lattice .var/art/holonomic81"
echo "=== products alone and plan per OpenBLAS core type (Husky lattice), core $core"
for type in default Haswell SkylakeX Cooperlake SapphireRapids; do
  if [ $type = default ]; then unset OPENBLAS_CORETYPE; else export OPENBLAS_CORETYPE=$type; fi
  echo "--- $type"
  timeout 120 python3 benchmarks/profile_runtime.py .var/art/husky_lattice --decisions 1500 --pin-core $core \
    $([ $type = default ] && echo --out $out/profile_default.json) 2>&1 | head -1
done
unset OPENBLAS_CORETYPE
echo "=== valuing only admissible candidates vs every one, one runtime"
python3 benchmarks/ab_valuation.py $arts --decisions 3072 --pin-core $core --out $out/ab_valuation.json
echo "=== A/B in one process (base b6b556c = session start, new $JAXNAV_COMMIT)"
python3 benchmarks/ab_runtime.py .t_head $arts --decisions 4000 --pin-core $core --out $out/ab.json
echo "=== export.bench (jaxnav bench runtime's worker): default, then --score-all"
for a in husky_lattice holonomic81; do
  for mode in "" "--score-all"; do
    python3 -m export.bench .var/art/$a --decisions 2560 --pin-core $core $mode > $out/bench_${a}${mode:+_score_all}.json
    python3 -c "import json,sys; r=json.load(open(sys.argv[1])); print(sys.argv[2], 'score_all' if r['score_all'] else 'default', 'p50 %.3f mean %.3f p90 %.3f p99 %.3f scene p99 %.3f | p50 all admissible %.3f, some rejected %.3f' % (r['p50_ms'], r['mean_ms'], r['p90_ms'], r['p99_ms'], r['scene_median_p99_ms'], r['p50_ms_all_admissible'], r['p50_ms_some_rejected']))" $out/bench_${a}${mode:+_score_all}.json $a
  done
done
