#!/usr/bin/env bash
# Run one benchmark command in two checkouts, alternated, to compare them in the same window.
#
#   bash bench/ab.sh BASE ROUNDS COMMAND...
#   e.g. git worktree add /work/base 0872018
#        bash bench/ab.sh /work/base 2 .venv/bin/python bench/fit.py split --iters 20
#
# COMMAND runs from the root of BASE and of this checkout in turn (base first), ROUNDS
# times each, niced; `.venv/bin/python` means this checkout's venv in both, and PYTHONPATH
# puts the running checkout's packages before the venv's editable install. Prints a header
# per run.
set -euo pipefail
HERE="$(cd "$(dirname "$0")/.." && pwd)"
BASE="$(cd "$1" && pwd)"; ROUNDS="$2"; shift 2
CMD=("$@")
[ "${CMD[0]}" = ".venv/bin/python" ] && CMD[0]="$HERE/.venv/bin/python"
for round in $(seq 1 "$ROUNDS"); do
    for tree in "$BASE" "$HERE"; do
        echo "=== round $round: $tree ($(git -C "$tree" rev-parse --short HEAD)) $(date +%T)"
        (cd "$tree" && PYTHONPATH="$tree${PYTHONPATH:+:$PYTHONPATH}" nice -n 5 "${CMD[@]}")
    done
done
