#!/usr/bin/env bash
# Renders the Sponza stand-in (160x120, 256 spp, max depth 8, uniform sky 1, the reference camera) with
# Mitsuba 3 llvm_ad_rgb and with gridlight on this machine, one after the other, and prints both times
# and the samples/s ratio (gridlight / Mitsuba; the goal is >= 1.5).
#
#   bash scripts/bench_vs_mitsuba.sh [SPP]      # needs ../shared (scenes + reference tool)
set -euo pipefail
cd "$(dirname "$0")/.."
SPP="${1:-256}"
SHARED="${SHARED:-../shared}"
TOOL="$SHARED/reference/tool"
VENV="${REF_VENV:-/tmp/refvenv}"
SCENE="$SHARED/scenes/sponza_dabrovic/sponza.gltf"
[ -f "$SCENE" ] || { echo "no $SCENE: set SHARED to the shared/ folder"; exit 1; }
[ -x "$VENV/bin/python" ] || REF_CYCLES=0 REF_VENV="$VENV" bash "$TOOL/setup.sh"

cargo build --release --locked -p gridlight-renderer --bin gridlight-worker >/dev/null
OUT="$(mktemp -d)"
mitsuba_log="$OUT/mitsuba.log"
"$VENV/bin/python" "$TOOL/render.py" "$SCENE" --out "$OUT/mitsuba.exr" --width 160 --height 120 \
  --spp "$SPP" --max-depth 8 --env 1,1,1 --lookat=-10,2,0.5,0,3,0 --yfov 60 | tee "$mitsuba_log"
mitsuba_s=$(grep -oE 'render [0-9.]+s' "$mitsuba_log" | grep -oE '[0-9.]+')
variant=$(grep -oE 'mitsuba [a-z_]+' "$mitsuba_log" | awk '{print $2}')

json=$(./target/release/gridlight-worker bench --only sponza --sponza "$SCENE" --width 160 --height 120 \
  --spp "$SPP" --max-depth 8 | tail -n 1)
echo "$json"
python3 - "$mitsuba_s" "$variant" "$json" <<'PY'
import json, sys
mitsuba_s, variant, g = float(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
samples = g["width"] * g["height"] * g["spp"]
print(json.dumps({
    "scene": "sponza_dabrovic 160x120", "spp": g["spp"], "max_depth": g["max_depth"],
    "mitsuba_variant": variant, "mitsuba_render_s": mitsuba_s, "mitsuba_samples_per_s": samples / mitsuba_s,
    "gridlight_adapter": g["adapter"], "gridlight_render_s": g["render_s"],
    "gridlight_samples_per_s": g["samples_per_s"],
    "ratio_gridlight_over_mitsuba": mitsuba_s / g["render_s"],
    "gridlight_kernel_s": g["kernel_s"],
}))
PY
