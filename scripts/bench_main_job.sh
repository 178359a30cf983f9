#!/usr/bin/env bash
# The README's main job (`gridlight-master run`: builtin Cornell box, 48 frames of 320x240, 60 s, two
# local workers) on a machine that never ran this build — Mesa's shader cache empty, so the workers
# compile their kernels inside the deadline — and then again with the cache filled.
#
#   bash scripts/bench_main_job.sh [OLD_DIR]
#
# OLD_DIR: a folder holding an older build's gridlight-worker beside a gridlight-master of the same
# protocol (the master starts the worker beside it; this build's master measures the old renderer),
# measured the same way first. Prints one JSON line per (build,
# cache): mean spp, the least spp of any pixel, and how many of the 48 frames got no sample.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked --bins >/dev/null
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT
BUILDS=("new|$PWD/target/release/gridlight-master")
[ -n "${1:-}" ] && BUILDS=("old|$1/gridlight-master" "${BUILDS[@]}")
for b in "${BUILDS[@]}"; do
  IFS='|' read -r label master <<<"$b"
  cache="$OUT/cache-$label"
  for state in cold warm; do
    out="$OUT/$label-$state"
    MESA_SHADER_CACHE_DIR="$cache" "$master" run --out "$out" >"$out.log" 2>&1
    python3 - "$label" "$state" "$out/summary.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[3]))
f = s["frame_mean_spp"]
print(json.dumps({"build": sys.argv[1], "shader_cache": sys.argv[2], "mean_spp": round(s["mean_spp"], 2),
                  "min_spp": s["min_spp"], "frames": len(f), "frames_without_samples": sum(1 for x in f if x == 0)}))
PY
  done
done
