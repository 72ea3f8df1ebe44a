#!/usr/bin/env bash
# `make test-loaded`: the whole test suite while one CPU hog per core keeps every core busy.
#
# The hogs are busy loops at the suite's own priority, started before it and killed by pid
# afterwards (also on Ctrl-C); the script exits with the suite's status.  Extra arguments go to
# pytest.  It checks that nothing in the suite or the nodes assumes an idle machine.
set -u
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
cores=$(nproc)
hogs=()
stop_hogs() {
    for pid in "${hogs[@]}"; do kill "$pid" 2>/dev/null; done
    for pid in "${hogs[@]}"; do wait "$pid" 2>/dev/null; done
    hogs=()
}
trap stop_hogs EXIT
trap 'stop_hogs; exit 130' INT TERM
for _ in $(seq "$cores"); do
    "$PY" -c 'while True: pass' &
    hogs+=("$!")
done
echo "test-loaded: $cores CPU hog(s) running (pids ${hogs[*]})"
start=$(date +%s)
"$PY" -m pytest -q test "$@"
status=$?
stop_hogs
echo "test-loaded: suite status $status after $(( $(date +%s) - start )) s under $cores hog(s)"
exit "$status"
