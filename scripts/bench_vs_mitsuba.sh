#!/usr/bin/env bash
# gridlight against Mitsuba 3 (llvm_ad_rgb, REF_SAMPLER=orthogonal: its best sampler, the fair peer) on
# the two scenes of ../shared/reference in their reference settings: the Cornell box (128x128, depth 8)
# and the Sponza stand-in (160x120, uniform sky 1, depth 8), same spp and seed on both sides.
#
#   bash scripts/bench_vs_mitsuba.sh [SPP] [RUNS] [--traversal auto|software|ray-query]
#                                    # default 256 spp, 3 runs, auto; needs ../shared
#
# Each run renders one scene with each renderer in turn (alternating, so the machine's mood falls on
# both); times are whole-process wall seconds (scene load, pipeline setup and the render, as a user
# waits for them, after one untimed warm-up render that fills the kernel caches), the median of RUNS. RMSE is against the shared high-spp reference. Printed, per
# scene, one JSON line:
#   samples_per_s_ratio  = gridlight's samples/s over Mitsuba's (Mitsuba's time / gridlight's, equal spp)
#   equal_quality_ratio  = Mitsuba's time / the time gridlight needs for Mitsuba's RMSE, taking RMSE
#                          proportional to 1/sqrt(time): (mitsuba_s / gridlight_s) * (gridlight_rmse /
#                          mitsuba_rmse)^-2. The goal (issue 15) is >= 1 on both scenes.
set -euo pipefail
cd "$(dirname "$0")/.."
TRAVERSAL=auto
POS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --traversal) TRAVERSAL="${2:?--traversal needs auto, software or ray-query}"; shift 2 ;;
    --traversal=*) TRAVERSAL="${1#--traversal=}"; shift ;;
    *) POS+=("$1"); shift ;;
  esac
done
SPP="${POS[0]:-256}"
RUNS="${POS[1]:-3}"
SHARED="$(cd "${SHARED:-../shared}" 2>/dev/null && pwd)" || { echo "no ../shared: set SHARED"; exit 1; }
TOOL="$SHARED/reference/tool"
VENV="${REF_VENV:-/tmp/refvenv}"
[ -x "$VENV/bin/python" ] || REF_CYCLES=0 REF_VENV="$VENV" bash "$TOOL/setup.sh"

# The workspace's features, so this reuses the build `cargo test --workspace --release` made.
cargo build --release --locked --workspace --bin gridlight-worker >/dev/null
WORKER="$PWD/target/release/gridlight-worker"
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT

# name | scene | reference | width | height | lookat | yfov | env ("" = none)
CASES=(
  "cornell|scenes/cornell_box/CornellBox.glb|reference/cornell_box_128_d8_8192spp.exr|128|128|-278,273,800,-278,273,0|39.3077|"
  "sponza|scenes/sponza_dabrovic/sponza.gltf|reference/sponza_160x120_env1_d8_4096spp.exr|160|120|-10,2,0.5,0,3,0|60|1,1,1"
)

now() { date +%s.%N; }
rmse() { "$VENV/bin/python" "$TOOL/compare.py" "$1" "$2" --json | "$VENV/bin/python" -c 'import json,sys; print(json.load(sys.stdin)["rmse"])'; }

for c in "${CASES[@]}"; do
  IFS='|' read -r name scene ref w h lookat yfov env <<<"$c"
  env_m=(); env_g=()
  if [ -n "$env" ]; then env_m=(--env "$env"); env_g=(--env "$env"); fi
  m_times=(); g_times=(); m_rmse=(); g_rmse=(); variant=""
  # One untimed render each at 1 spp first: the first run of a build compiles the kernels (lavapipe:
  # about 15 s, then Mesa's shader cache; Dr.Jit: its own cache), which a user pays once, not per
  # render.
  REF_SAMPLER=orthogonal "$VENV/bin/python" "$TOOL/render.py" "$SHARED/$scene" --out "$OUT/warm.exr" \
    --width "$w" --height "$h" --spp 1 --max-depth 8 "${env_m[@]}" "--lookat=$lookat" --yfov "$yfov" \
    >/dev/null 2>&1 || true
  "$WORKER" render --scene "$SHARED/$scene" --materials lambert "--lookat=$lookat" --yfov "$yfov" \
    --max-depth 8 --frames 0..1 --width "$w" --height "$h" --spp 1 "${env_g[@]}" --out "$OUT/warm" \
    --traversal "$TRAVERSAL" >/dev/null 2>&1 || true
  for run in $(seq 1 "$RUNS"); do
    t0=$(now)
    REF_SAMPLER=orthogonal "$VENV/bin/python" "$TOOL/render.py" "$SHARED/$scene" --out "$OUT/m-$name.exr" \
      --width "$w" --height "$h" --spp "$SPP" --max-depth 8 --seed 7 "${env_m[@]}" \
      "--lookat=$lookat" --yfov "$yfov" >"$OUT/m-$name.log" 2>&1 \
      || { cat "$OUT/m-$name.log"; exit 1; }
    t1=$(now)
    m_times+=("$(python3 -c "print($t1 - $t0)")")
    variant=$(grep -oE 'mitsuba [a-z_]+' "$OUT/m-$name.log" | awk '{print $2}')
    m_rmse+=("$(rmse "$OUT/m-$name.exr" "$SHARED/$ref")")
    t0=$(now)
    "$WORKER" render --scene "$SHARED/$scene" --materials lambert --seed 7 "--lookat=$lookat" \
      --yfov "$yfov" --max-depth 8 --frames 0..1 --width "$w" --height "$h" --spp "$SPP" \
      "${env_g[@]}" --traversal "$TRAVERSAL" --out "$OUT/g-$name" >"$OUT/g-$name.log" 2>&1 \
      || { cat "$OUT/g-$name.log"; exit 1; }
    t1=$(now)
    g_times+=("$(python3 -c "print($t1 - $t0)")")
    g_rmse+=("$(rmse "$OUT/g-$name/frame_0000.exr" "$SHARED/$ref")")
  done
  adapter=$("$WORKER" bench --only cornell --width 8 --height 8 --spp 1 2>/dev/null | tail -n 1 \
    | python3 -c 'import json,sys; print(json.load(sys.stdin)["adapter"])' || echo unknown)
  # The traversal the renders took (auto resolves per adapter), from the worker's own log line.
  traversal=$(grep -oE '\(traversal [a-z-]+\)' "$OUT/g-$name.log" | head -n 1 | tr -d '()' | awk '{print $2}')
  python3 - "$name" "$w" "$h" "$SPP" "$variant" "$adapter" "${m_times[*]}" "${g_times[*]}" \
    "${m_rmse[*]}" "${g_rmse[*]}" "${traversal:-unknown}" <<'PY'
import json, statistics, sys
name, w, h, spp, variant, adapter = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], sys.argv[6]
mt, gt, mr, gr = ([float(x) for x in a.split()] for a in sys.argv[7:11])
traversal = sys.argv[11]
m_s, g_s = statistics.median(mt), statistics.median(gt)
m_e, g_e = statistics.median(mr), statistics.median(gr)
samples = w * h * spp
print(json.dumps({
    "scene": f"{name} {w}x{h}", "spp": spp, "max_depth": 8, "runs": len(mt),
    "mitsuba_variant": variant, "mitsuba_sampler": "orthogonal", "gridlight_adapter": adapter,
    "traversal": traversal,
    "mitsuba_s": round(m_s, 3), "gridlight_s": round(g_s, 3),
    "mitsuba_rmse": m_e, "gridlight_rmse": g_e,
    "mitsuba_samples_per_s": samples / m_s, "gridlight_samples_per_s": samples / g_s,
    "samples_per_s_ratio": m_s / g_s,
    "equal_quality_ratio": (m_s / g_s) * (m_e / g_e) ** 2,
    "mitsuba_s_runs": mt, "gridlight_s_runs": gt,
}))
PY
done
