#!/bin/bash
# scripts/live_latency_at.sh COMMIT [config-json]: one live session at 30 fps for 20 s (scripts/load_test.py of the
# checkout as the client) against the server of COMMIT (a detached worktree beside the checkout); prints one line
c=$1; cfg=${2:-}
repo=$(git rev-parse --show-toplevel); d=$repo/../omgs-at-$c
[ -d $d ] || git -C $repo worktree add --detach $d $c >/dev/null 2>&1
source $repo/.venv/bin/activate
args=(--sessions 1 --seconds 20 --fps 30 --mode live --json)
[ -n "$cfg" ] && args+=(--config "$cfg")
PYTHONPATH=$d:$d/server:$d/client python $repo/scripts/load_test.py "${args[@]}" 2>/dev/null | tail -1 | python3 -c "
import json,sys; d=json.loads(sys.stdin.read()); r=d.get('result',d)
print('$c', '$cfg', {k:r.get(k) for k in ['poses','skipped','pose_latency_ms_p50','pose_latency_ms_p99','server_push_ms_mean']})"
