#!/usr/bin/env bash
# Builds the source trees that benchmarks/gpu_call_s24a.sh times against this checkout (git-ignored; run from the
# repository root, then carry them: run(carry=[".whl", ".t_fb08810", ...])):
#   .t_<commit>    the code of a past commit (fb08810: 11.9 M social-force steps/s on an H100 in session 22;
#                  a13e2b7, 2a7c0b5, 0a0914b: the later session-22 changes one by one)
#   .t_topk        bc9afb1 (the code before session 25's fix) with ranking.smallest_k as lax.top_k (the ranking
#                  before 2a7c0b5; since session 25 HEAD's default off the CPU, and JAXNAV_RANKING=top_k|counts
#                  picks either form without a tree)
#   .t_onestage    HEAD with the worker placement in one stage (_FIRST_CANDIDATES = 16, as before 0a0914b)
#   .t_dense       HEAD with sparse.where_needed as a dense where (no data-dependent while loop: the staged
#                  placement and ORCA's linearProgram3)
# Each patch changes speed only (the tests keep each pair of forms equal).
set -euo pipefail
tree() {  # name, commit
  rm -rf "$1" && mkdir "$1"
  git archive "$2" jaxnav envs eval training configs export pyproject.toml | tar -x -C "$1"
  grep -qx "/$1/" .git/info/exclude 2>/dev/null || echo "/$1/" >> .git/info/exclude
}
for commit in ${COMMITS:-fb08810 a13e2b7 2a7c0b5 0a0914b}; do tree ".t_$commit" "$commit"; done
tree .t_topk bc9afb1
python3 - <<'EOF'
from pathlib import Path
p = Path(".t_topk/jaxnav/ranking.py"); s = p.read_text()
old = "    n = values.shape[-1]\n    k = int(k)\n"
assert old in s, "ranking.smallest_k changed: update benchmarks/ab_trees.sh"
p.write_text(s.replace(old, "    import jax\n    return jax.lax.top_k(-values, int(k))[1].astype(jnp.int32)\n" + old, 1))
EOF
tree .t_onestage HEAD
sed -i 's/^_FIRST_CANDIDATES = 4 /_FIRST_CANDIDATES = 16 /' .t_onestage/envs/site_workers.py
grep -q '^_FIRST_CANDIDATES = 16 ' .t_onestage/envs/site_workers.py
tree .t_dense HEAD
python3 - <<'EOF'
from pathlib import Path
p = Path(".t_dense/jaxnav/sparse.py"); s = p.read_text()
old = "    return _single(fn, chunk_fraction)(jnp.asarray(needed, bool), tuple(operands), default)"
assert old in s, "sparse.where_needed changed: update benchmarks/ab_trees.sh"
p.write_text(s.replace(old, "    out = fn(*operands)\n    needed = jnp.asarray(needed, bool)\n"
                            "    return jax.tree.map(lambda o, d: jnp.where(needed, o, d), out, default)"))
EOF
du -sh .t_* | tr '\n' ' '; echo
