#!/usr/bin/env bash
# The load test: `gpmpc load` at concurrency 1, 8 and 32 against a server that is
# training two sessions at the same time, both sessions driven at once. Writes one JSON
# report per level (and the trainers' progress around it) to results/load/.
#
#   scripts/load-test.sh [DURATION] [SERVER_TOML] [OUT_DIR]
#   (defaults: 20s per level, the built-in defaults, results/load)
set -euo pipefail
cd "$(dirname "$0")/.."
duration="${1:-20s}"
config=()
[ -n "${2:-}" ] && config=(--config "$2")
out="${3:-results/load}"
cargo build --workspace --release --example feed >/dev/null
bin=target/release
mkdir -p "$out"

addr_file=$(mktemp)
"$bin/gpmpc-server" "${config[@]}" --listen 127.0.0.1:0 --print-addr >"$addr_file" 2>"$out/server.log" &
server=$!
trap 'kill $server 2>/dev/null || true; rm -f "$addr_file"' EXIT
for _ in $(seq 50); do [ -s "$addr_file" ] && break; sleep 0.1; done
url="http://$(head -1 "$addr_file")"

# Two Pendulum-shaped sessions with 3000 transitions each: 3000 updates due per trainer.
mapfile -t ids < <("$bin/examples/feed" --server "$url" --sessions 2 --transitions 3000)
echo "sessions: ${ids[*]}"

progress() {
  for id in "${ids[@]}"; do
    "$bin/gpmpc" --server "$url" status --session "$id" --json |
      python3 -c 'import json,sys; s=json.load(sys.stdin); print(s["session_id"][:8], "updates", s["updates_done"], "/", s["updates_due"], s["trainer_state"])'
  done
}

for c in 1 8 32; do
  echo "== concurrency $c"
  progress | tee "$out/c$c.before.txt"
  "$bin/gpmpc" --server "$url" load --session "${ids[0]}" --session "${ids[1]}" \
    --concurrency "$c" --duration "$duration" --json >"$out/c$c.json"
  progress | tee "$out/c$c.after.txt"
  python3 - "$out/c$c.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
print(f"calls {r['calls']} ok {r['ok']} errors {r['errors_by_code']} p50 {r['p50_us']/1e3:.1f} ms "
      f"p99 {r['p99_us']/1e3:.1f} ms  overload p99 {r['overload_p99_us']/1e3:.2f} ms max {r['overload_max_us']/1e3:.2f} ms")
for sid, s in r.get("per_session", {}).items():
    print(f"  {sid[:8]}: ok {s['ok']} p50 {s['p50_us']/1e3:.1f} ms p99 {s['p99_us']/1e3:.1f} ms errors {s['errors_by_code']}")
PY
done
