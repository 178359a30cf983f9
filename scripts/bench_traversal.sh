#!/usr/bin/env bash
# The renderer's traversals side by side, and against an older build: `gridlight-worker bench` on the
# Cornell box and the Sponza stand-in, alternating old / new-software / new-ray-query in every round
# (so the machine's mood falls on all three), then start-up with an empty and a warm Mesa shader cache.
#
#   bash scripts/bench_traversal.sh [OLD_WORKER] [SPP] [ROUNDS]
#
# OLD_WORKER: a gridlight-worker binary of an earlier build (e.g. built from a `git worktree` of the
# previous commit); without it only this build's two traversals run. Default 128 spp, 3 rounds; needs
# ../shared for Sponza (else Cornell only). Prints one JSON line per (build, traversal, scene) with the
# medians over rounds: samples_per_s, rays_per_s (tile job), mqs_samples_per_s (the MQS-shaped job),
# then one line per (build, traversal) with start-up seconds, cold (empty shader cache) and warm: the
# whole process of a tiny bench (process_s) and, for builds that report it, its steps.
set -euo pipefail
cd "$(dirname "$0")/.."
OLD="${1:-}"
SPP="${2:-128}"
ROUNDS="${3:-3}"
cargo build --release --locked --workspace --bin gridlight-worker >/dev/null
NEW="$PWD/target/release/gridlight-worker"
OUT="$(mktemp -d)"
trap 'rm -rf "$OUT"' EXIT
SPONZA=()
[ -f ../shared/scenes/sponza_dabrovic/sponza.gltf ] && SPONZA=(--sponza ../shared/scenes/sponza_dabrovic/sponza.gltf)

# label | binary | extra flags
RUNNERS=("new-software|$NEW|--traversal software" "new-ray-query|$NEW|--traversal ray-query")
[ -n "$OLD" ] && RUNNERS=("old|$OLD|" "${RUNNERS[@]}")

# Warm the caches once per runner (the first start of a build compiles the kernels).
for r in "${RUNNERS[@]}"; do
  IFS='|' read -r label bin flags <<<"$r"
  # shellcheck disable=SC2086
  "$bin" bench --spp 1 --width 8 --height 8 "${SPONZA[@]}" $flags >/dev/null 2>&1
done
for round in $(seq 1 "$ROUNDS"); do
  for r in "${RUNNERS[@]}"; do
    IFS='|' read -r label bin flags <<<"$r"
    # shellcheck disable=SC2086
    "$bin" bench --spp "$SPP" "${SPONZA[@]}" $flags 2>/dev/null | sed "s/^{/{\"build\":\"$label\",\"round\":$round,/" >>"$OUT/runs.jsonl"
  done
done
# Start-up: a fresh cache folder is a machine that never ran this build; the second start finds it.
for r in "${RUNNERS[@]}"; do
  IFS='|' read -r label bin flags <<<"$r"
  cache="$OUT/cache-$label"
  for state in cold warm; do
    t0=$(date +%s.%N)
    # shellcheck disable=SC2086
    MESA_SHADER_CACHE_DIR="$cache" "$bin" bench --only cornell --spp 1 --width 8 --height 8 $flags 2>/dev/null \
      >"$OUT/one.json"
    t1=$(date +%s.%N)
    # Whole-process seconds: the old build's bench does not time its first dispatch, where lavapipe
    # compiles.
    sed "s/^{/{\"build\":\"$label\",\"cache\":\"$state\",\"process_s\":$(python3 -c "print($t1 - $t0)"),/" \
      "$OUT/one.json" >>"$OUT/startup.jsonl"
  done
done
python3 - "$OUT/runs.jsonl" "$OUT/startup.jsonl" <<'PY'
import json, statistics, sys
runs = [json.loads(l) for l in open(sys.argv[1])]
keys = sorted({(r["build"], r["scene"]) for r in runs}, key=lambda k: (k[1], k[0]))
for build, scene in keys:
    rs = [r for r in runs if (r["build"], r["scene"]) == (build, scene)]
    med = lambda k: statistics.median(r[k] for r in rs)
    print(json.dumps({
        "build": build, "scene": scene, "traversal": rs[0].get("traversal", "software"),
        "spp": rs[0]["spp"], "width": rs[0]["width"], "height": rs[0]["height"], "rounds": len(rs),
        "samples_per_s": round(med("samples_per_s")), "rays_per_s": round(med("rays_per_s")),
        "mqs_samples_per_s": round(med("mqs_samples_per_s")),
        "samples_per_s_runs": [round(r["samples_per_s"]) for r in rs],
        "adapter": rs[0]["adapter"],
    }))
for l in open(sys.argv[2]):
    s = json.loads(l)
    st = s.get("startup_s", {})
    print(json.dumps({
        "build": s["build"], "cache": s["cache"], "traversal": s.get("traversal", "software"),
        "process_s": round(s["process_s"], 2), "setup_s": round(s["setup_s"], 3),
        "first_dispatch_s": round(st["first_dispatch"], 3) if st else None,
        "startup_s": {k: round(v, 3) for k, v in st.items()},
    }))
PY
