#!/usr/bin/env bash
# The end-to-end tests, RUNS times in a row from a fresh clone of this repository's HEAD, optionally
# with a CPU-bound process beside them (issue 15: "ten runs in a row, with and without a CPU hog").
#
#   bash bench/e2e_repeat.sh [RUNS] [--hog] [TEST ...]      (default 10 runs, no hog)
#
# Each run is `python3 -m pytest` over every test that starts processes (SITL, hub, nodes,
# launcher: 12 files and the fault matrix's MAVLink test), or over the TESTs given (pytest node
# ids, "tests/test_faults.py::test_..."), in a new random order; a line per run goes to the
# terminal and to bench/results/e2e-repeat[-NAME][-hog].txt (NAME: the first TEST's file, when
# TESTs are given), ending with the count of runs that passed (the first run's log, with its
# slowest tests and its skips, and every failing run's beside it). The clone is
# installed into its own virtual environment (with the system's packages, so nothing is
# downloaded) so that the installed `mpf_outer` is the clone's, not this checkout's.
set -euo pipefail
runs=10
hog=0
tests=()
for a in "$@"; do
    case "$a" in
        --hog) hog=1 ;;
        tests/*) tests+=("$a") ;;
        ''|*[!0-9]*) echo "usage: bash bench/e2e_repeat.sh [RUNS] [--hog] [tests/FILE.py[::TEST] ...]" >&2; exit 2 ;;
        *) runs="$a" ;;
    esac
done
here="$(cd "$(dirname "$0")/.." && pwd)"
suffix=""
if [ "${#tests[@]}" -gt 0 ]; then
    first="${tests[0]%%::*}"
    suffix="-$(basename "$first" .py)"
fi
[ "$hog" = 1 ] && suffix="$suffix-hog"
out="$here/bench/results/e2e-repeat$suffix.txt"
work="$(mktemp -d /tmp/mpf-e2e-XXXXXX)"
hog_pid=""
test_pid=""
cleanup() {      # the hog, a pytest still running and whatever its tests had started, the clone
    [ -n "$hog_pid" ] && kill "$hog_pid" 2>/dev/null
    if [ -n "$test_pid" ]; then        # pytest leads its own process group (setsid): a TERM stops it
        kill -TERM -- "-$test_pid" 2>/dev/null    # before its fixtures' teardown, so the group goes too
        wait "$test_pid" 2>/dev/null
    fi
    rm -rf "$work"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

git clone --quiet "$here" "$work/clone"
python3 -m venv --system-site-packages "$work/venv"
"$work/venv/bin/python" -m pip install --quiet --no-deps -e "$work/clone" >/dev/null
export PATH="$work/venv/bin:$PATH"
cd "$work/clone"
files=(tests/test_fleet_run.py tests/test_loopback_fleet.py tests/test_loopback_node.py tests/test_lockstep.py
       tests/test_netns.py tests/test_n2k_fleet.py tests/test_sitl_clients.py tests/test_procs.py
       tests/test_fleet_nodes.py tests/test_sitl_wire.py tests/test_latency.py tests/test_nmea2000.py
       tests/test_faults.py::test_three_rows_of_the_fault_matrix_over_mavlink)
[ "${#tests[@]}" -gt 0 ] && files=("${tests[@]}")
if [ "$hog" = 1 ]; then
    python3 -c "while True: pass" &
    hog_pid=$!
fi
{
    echo "# $(date -u +%FT%TZ) $(git rev-parse --short HEAD), $runs runs, hog=$hog, $(nproc) cores"
    echo "# python3 -m pytest -q ${files[*]}"
} | tee "$out"
passed=0
for i in $(seq 1 "$runs"); do
    t0=$(date +%s)
    setsid python3 -m pytest -q -rs --durations=25 -p no:cacheprovider "${files[@]}" > "$work/run.log" 2>&1 &
    test_pid=$!
    if wait "$test_pid"; then          # (waited on in the background, so a TERM stops the loop at once)
        verdict=pass; passed=$((passed + 1))
    else
        verdict=FAIL
    fi
    test_pid=""
    summary="$(grep -E '^(FAILED|ERROR)|[0-9]+ (passed|failed)' "$work/run.log" | tail -6 | tr '\n' ' ')"
    left=0                                   # processes of this clone's still running
    for pid in $(pgrep -f 'sitl|mpf_outer|fleet' || true); do
        case "$(readlink "/proc/$pid/cwd" 2>/dev/null)" in "$work"*) left=$((left + 1)) ;; esac
    done
    echo "run $i: $verdict in $(( $(date +%s) - t0 )) s; $summary; processes left after it: $left" | tee -a "$out"
    # the first run's log (its slowest tests, its skips) and every failing run's are kept
    if [ "$verdict" = FAIL ] || [ "$i" = 1 ]; then cp "$work/run.log" "$out.run$i.log"; fi
done
echo "$passed of $runs runs passed" | tee -a "$out"
[ "$passed" = "$runs" ]
