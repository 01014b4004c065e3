#!/usr/bin/env bash
# Starts a VeriSpace fabric on one machine: a zenoh router, a sampler, N verifier replicas and
# the coordinator, each as its own process, and stops them all on Ctrl-C or when one exits.
#
#   deploy/launch.sh [--replicas N] [--instruments] [--router-port P] [--http-base-port B]
#
#   --replicas N        verifier replicas to start (default 2)
#   --instruments       serve the benchmark harness's fixed-cost sampler and scorer instead of
#                       a real policy and model: to try the fabric, its metrics and a robot
#                       client without GPUs (the scores they return mean nothing)
#   --router-port P     router TCP port (default 7447)
#   --http-base-port B  coordinator /metrics on B, sampler on B+1, replica i on B+2+i (default 9100)
#
# The router is `zenohd` when it is on PATH, else `verispace router`. Builds nothing: run
# `cargo build --release --workspace` first. Logs go to $VERISPACE_LOG_DIR (default target/launch-logs).
set -euo pipefail
cd "$(dirname "$0")/.."

replicas=2
instruments=0
router_port=7447
http_base=9100
while [ $# -gt 0 ]; do
  case "$1" in
    --replicas) replicas="$2"; shift 2 ;;
    --instruments) instruments=1; shift ;;
    --router-port) router_port="$2"; shift 2 ;;
    --http-base-port) http_base="$2"; shift 2 ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

bin=target/release
for b in verispace verispace-coordinator verispace-sampler verispace-verifier; do
  [ -x "$bin/$b" ] || { echo "missing $bin/$b: run cargo build --release --workspace" >&2; exit 1; }
done
logs="${VERISPACE_LOG_DIR:-target/launch-logs}"
mkdir -p "$logs"

pids=()
stop() {
  trap - INT TERM EXIT
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  echo "all processes stopped"
}
trap stop INT TERM EXIT

start() { # name, command...
  local name="$1"; shift
  "$@" >"$logs/$name.log" 2>&1 &
  pids+=("$!")
  echo "started $name (pid $!, log $logs/$name.log)"
}

if command -v zenohd >/dev/null 2>&1; then
  start router zenohd -c deploy/zenohd.json5 --listen "tcp/127.0.0.1:$router_port"
else
  start router "$bin/verispace" router -c deploy/zenohd.json5 --listen "tcp/127.0.0.1:$router_port"
fi
sleep 0.5

net=(--set "zenoh.config_file=\"deploy/zenoh-client.json5\"" --set "zenoh.connect=[\"tcp/127.0.0.1:$router_port\"]")
http() { echo "http_addr=\"127.0.0.1:$1\""; }

if [ "$instruments" = 1 ]; then
  start sampler "$bin/verispace" bench-instrument sampler --cost-ms 20 "${net[@]}" --set "$(http $((http_base + 1)))" \
    --set 'speculate={k=8,temperature=1.0}'
else
  start sampler "$bin/verispace-sampler" -c deploy/sampler.toml "${net[@]}" --set "$(http $((http_base + 1)))"
fi
for i in $(seq 0 $((replicas - 1))); do
  if [ "$instruments" = 1 ]; then
    start "replica-$i" "$bin/verispace" bench-instrument scorer --scene-ms 10 --per-candidate-ms 5 "${net[@]}" \
      --set "id=\"replica-$i\"" --set "$(http $((http_base + 2 + i)))"
  else
    start "replica-$i" "$bin/verispace-verifier" -c deploy/verifier.toml "${net[@]}" \
      --set "id=\"replica-$i\"" --set "$(http $((http_base + 2 + i)))"
  fi
done
start coordinator "$bin/verispace-coordinator" -c deploy/coordinator.toml "${net[@]}" --set "$(http "$http_base")"

echo "router: tcp/127.0.0.1:$router_port"
echo "metrics: http://127.0.0.1:$http_base/metrics (coordinator), :$((http_base + 1)) (sampler), :$((http_base + 2))... (replicas)"
echo "robots publish on verispace/robot/<id>/observation (docs/protocol.md); Ctrl-C stops everything"
# Stop everything as soon as any process exits.
wait -n "${pids[@]}" || true
echo "a process exited; see $logs" >&2
