import os, sys, time, collections
os.environ["OPENBLAS_NUM_THREADS"]="1"
os.sched_setaffinity(0,{1})
import numpy as np
from export.artifact import random_artifact
from export.runtime import load_artifact
from export.bench import scenes
from export.types import RobotInput, WorkersInput, ObstaclesInput
cs = sys.argv[1] if len(sys.argv)>1 else "husky_lattice"
d = f"/tmp/s31/art_{cs}"
if not os.path.exists(d):
    random_artifact(d, candidate_set=cs)
rt = load_artifact(d)
pool = scenes(np.random.default_rng(0), 256, 5, rt.config.kinematics)
inputs = [(RobotInput(**r), WorkersInput(**p), ObstaclesInput(**o)) for r,p,o in pool]
for i in range(300): rt.plan(*inputs[i%256])
counts = collections.Counter()
def prof(frame, event, arg):
    if event == "c_call": counts[getattr(arg,'__qualname__',str(arg))]+=1
    elif event=="call": counts["py:"+frame.f_code.co_name]+=1
sys.setprofile(prof); rt.plan(*inputs[5]); sys.setprofile(None)
print("total calls", sum(counts.values()))
print(counts.most_common(40))
t=[]
for i in range(3000):
    s=time.perf_counter(); rt.plan(*inputs[i%256]); t.append(time.perf_counter()-s)
t=np.array(t)*1e3; print("plan p50 %.3f p90 %.3f p99 %.3f"%tuple(np.percentile(t,[50,90,99])))
