#!/usr/bin/env bash
# The device check of a real-VLA pipeline: record -> SAE -> one zero-out on the chosen device, with the capture
# overhead of recording and the SAE's rows/s (docs/real_vlas.md, "On a GPU").
#
#   benchmarks/gpu_check.sh [--device cuda|cpu|auto] [--policy openvla:<folder>] [--out DIR]
#
# Default policy: a tiny random 7-d OpenVLA checkpoint in the released layout, written here (LIBERO statistics
# under libero_10_no_noops). World: libero when the libero extra is installed (upstream's protocol, 7-d actions),
# else metaworld (the 7-d -> 4-d map, logged as never evaluated upstream). Timings:
#   * act_s / act_with_capture_s: one policy step on a batch of 2 LIBERO / Meta-World observations, without and
#     with the site captured to host memory (as `eventsae record` stores it), medians of CAPTURE_REPS (8)
#     interleaved pairs in ABBA order; capture_overhead is their ratio less one (noise on a loaded machine);
#   * record_cmd_s / record_nosite_cmd_s / zero_out_cmd_s: wall times of the commands, loading included;
#   * sae_rows_per_s: encode + decode rows of a top-k SAE at d_in -> d_sae (SAE_DIN, SAE_DSAE; default
#     4096 -> 32768 on CUDA, 1024 -> 8192 on the CPU, where 4096 -> 32768 needs 1 GB of weights), batches of
#     SAE_ROWS (4096) rows, on the device.
# Every stage of the pipeline runs on --device: the record commands' policy, the SAE's training, calibration and
# diagnostics (`sae train`), the codes' encoding (`codes`, `rank`) and the zero-out's policy and edits. Results:
# DIR/gpu_check.json (default DIR: a new temporary folder, printed).
set -euo pipefail
cd "$(dirname "$0")/.."
DEVICE=auto POLICY="" OUT=""
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --policy) POLICY="$2"; shift 2 ;;
    --out) OUT="$2"; shift 2 ;;
    *) echo "gpu_check.sh: unknown argument $1 (--device, --policy, --out)" >&2; exit 2 ;;
  esac
done
OUT="${OUT:-$(mktemp -d -t eventsae-gpu-check-XXXXXX)}"
mkdir -p "$OUT"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PY="${PYTHON:-python}"

if "$PY" -c "import libero.libero" >/dev/null 2>&1; then
  WORLD=libero SUITE=libero_10
  TASK="$("$PY" -c "from eventsae.envs.libero_suites import LIBERO_SUITES; print(LIBERO_SUITES['libero_10'][0])")"
else
  WORLD=metaworld SUITE=default TASK=reach-v3
fi
if [ -z "$POLICY" ]; then
  "$PY" - "$OUT/tiny-openvla-7d" <<'PYCODE'
import sys
from eventsae.policies.openvla import write_tiny_openvla
write_tiny_openvla(sys.argv[1], action_dim=7, seed=3, norm_key="libero_10_no_noops",
                   q01=[-0.9, -0.8, -0.9, -0.1, -0.1, -0.2, 0.0], q99=[0.9, 0.8, 0.9, 0.1, 0.1, 0.2, 1.0],
                   mask=[True] * 6 + [False])
PYCODE
  POLICY="openvla:$OUT/tiny-openvla-7d"
fi
SITE="${SITE:-backbone.blocks.1.hook_resid_post}"
EPISODES="${EPISODES:-2}" STEPS="${STEPS:-6}"
common=(--policy "$POLICY" --world "$WORLD" --suite "$SUITE" --tasks "$TASK" -n "$EPISODES" --batch-size "$EPISODES"
        --max-steps "$STEPS" --device "$DEVICE")

now() { "$PY" -c "import time; print(time.time())"; }
t0=$(now); eventsae record --run "$OUT/run-nosite" "${common[@]}"; t1=$(now)
eventsae record --run "$OUT/run" "${common[@]}" --site "$SITE"; t2=$(now)
eventsae sae train --run "$OUT/run" --site "$SITE" --steps 30 --batch-size 64 --d-sae 64 --k 4 --device "$DEVICE" \
  --no-progress
"$PY" - "$OUT/run" "$TASK" <<'PYCODE'
import sys
import pandas as pd
from eventsae.layout import RunLayout
from eventsae.rollouts import Rollouts
run, task = sys.argv[1], sys.argv[2]
steps = Rollouts.open(run).steps()
rows = [(int(e), task, t, name, True) for e in sorted(steps.episode.unique()) for t, name in ((1, "early"), (3, "late"))]
RunLayout(run).clusters.parent.mkdir(parents=True, exist_ok=True)
pd.DataFrame(rows, columns=["episode", "task", "t", "cluster", "recurring"]).to_parquet(RunLayout(run).clusters, index=False)
PYCODE
eventsae codes --run "$OUT/run" --site "$SITE" --aggregation kind_mean:action --device "$DEVICE" --no-progress
eventsae rank --run "$OUT/run" --site "$SITE" --k 2 --aggregation kind_mean:action --device "$DEVICE" --no-progress
t3=$(now)
eventsae evaluate zero-out --run "$OUT/run" --site "$SITE" --world "$WORLD" --tasks "$TASK" --episodes 1 \
  --batch-size 1 --max-steps 3 --rankings event_aligned --k 2 --device "$DEVICE" --no-progress
t4=$(now)

"$PY" - "$OUT" "$DEVICE" "$WORLD" "$POLICY" "$SITE" "$TASK" "$t0" "$t1" "$t2" "$t3" "$t4" <<'PYCODE'
import json, os, sys, time
import numpy as np
import torch
from eventsae.devices import open_policy_on, resolve_device
from eventsae.envs.worlds import policy_action_dim, policy_protocol, world_env_factory
from eventsae.recording import SiteBuffers
from eventsae.sae.model import BatchTopKSAE
from eventsae.sites import capture
out, device, world, policy_spec, site, task = sys.argv[1:7]
t0, t1, t2, t3, t4 = map(float, sys.argv[7:12])
dev = resolve_device(device)

def sync():
    if dev.startswith("cuda"):
        torch.cuda.synchronize()

# capture overhead, in process: the same observations acted on with and without the site recorded to host memory
pol = open_policy_on(policy_spec, device)
env = world_env_factory(world, image_size=64, action_dim=policy_action_dim(pol, world),
                        protocol=policy_protocol(pol, world))(task, 2)
try:
    obs = env.reset([0, 1], [0, 1])
finally:
    env.close()
reps = int(os.environ.get("CAPTURE_REPS", 8))
def one_act(with_site: bool) -> float:
    pol.reset(2, seeds=[0, 1])
    sync()
    start = time.perf_counter()
    if with_site:
        with capture(pol, [site], SiteBuffers([site], None, np.dtype("float16"))):
            pol.act(obs)
    else:
        pol.act(obs)
    sync()
    return time.perf_counter() - start
one_act(False), one_act(True)  # warm-up
times = {False: [], True: []}
for i in range(reps):  # interleaved in ABBA order (the first of a pair runs slower), medians
    for with_site in ((False, True) if i % 2 == 0 else (True, False)):
        times[with_site].append(one_act(with_site))
plain, captured = float(np.median(times[False])), float(np.median(times[True]))

d_in = int(os.environ.get("SAE_DIN", 4096 if dev.startswith("cuda") else 1024))
d_sae = int(os.environ.get("SAE_DSAE", 32768 if dev.startswith("cuda") else 8192))
rows = int(os.environ.get("SAE_ROWS", 4096))
sae = BatchTopKSAE(d_in, d_sae, k=64, activation="topk").to(dev).eval()
x = torch.randn(rows, d_in, device=dev)
with torch.inference_mode():
    sae.decode(sae.encode(x)); sync()  # warm-up
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < 3.0 or n < 2:
        sae.decode(sae.encode(x)); n += 1
    sync()
    secs = time.perf_counter() - start
res = {"device": dev, "gpu": torch.cuda.get_device_name(0) if dev.startswith("cuda") else None, "world": world,
       "policy": policy_spec, "site": site, "act_s": round(plain, 4), "act_with_capture_s": round(captured, 4),
       "capture_overhead": round(captured / plain - 1.0, 3), "record_nosite_cmd_s": round(t1 - t0, 2),
       "record_cmd_s": round(t2 - t1, 2), "zero_out_cmd_s": round(t4 - t3, 2),
       "sae": f"{d_in} -> {d_sae} (top-64, float32, {rows} rows a batch)", "sae_rows_per_s": round(rows * n / secs)}
with open(os.path.join(out, "gpu_check.json"), "w") as f:
    json.dump(res, f, indent=1)
print(json.dumps(res, indent=1))
PYCODE
echo "gpu_check.sh: results in $OUT/gpu_check.json"
