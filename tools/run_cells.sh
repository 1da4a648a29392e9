#!/usr/bin/env bash
# Runs cells of a planned sweep one at a time, in the order given (controls early, say), skipping
# finished ones; `idp3 sweep run-cell` resumes a training from its latest checkpoint. After each
# cell the finished cells are published into results/NAME/ (tools/publish_results.sh; commit them
# by hand), so a session that ends mid-table loses at most the cell it was running.
#
#   tools/run_cells.sh SWEEP_DIR NAME "COMMAND" INDEX...
#
# IDP3 names the binary (default target/release/idp3; pin a copy so rebuilds do not change a
# table halfway) and IDP3_COMMIT the commit it was built from (RUN.md's commit; default the
# checkout's HEAD); WALL_FILE, if set, is a file whose text goes into RUN.md as the wall time.
# To resume a committed table on a fresh clone: `cp -r results/NAME DIR`, then run this on DIR
# with the same indices (finished cells are kept; the stages the rest need are recomputed).
set -uo pipefail
sweep="${1:?usage: run_cells.sh SWEEP_DIR NAME COMMAND INDEX...}"
name="${2:?name}"
command="${3:?command}"
shift 3
[ $# -gt 0 ] || { echo "no cell indices given" >&2; exit 2; }
root="$(cd "$(dirname "$0")/.." && pwd)"
bin="${IDP3:-$root/target/release/idp3}"
test -f "$sweep/plan.json" || { echo "$sweep has no plan.json: plan it first (idp3 sweep plan)" >&2; exit 1; }
for i in "$@"; do
  case "$i" in '' | *[!0-9]*) echo "not a cell index: $i" >&2; exit 2 ;; esac
done
log="$sweep/run_cells.log"
for i in "$@"; do
  done_cell=$(find "$sweep/cells" -maxdepth 2 -path "*/$(printf '%04d' "$i")_*/result.json" 2>/dev/null | head -1)
  [ -n "$done_cell" ] && continue
  echo "cell $i start $(date -u +%FT%TZ)" >> "$log"
  "$bin" sweep run-cell "$sweep" --index "$i" > "$sweep/cell_$i.log" 2>&1
  rc=$?
  echo "cell $i end rc=$rc $(date -u +%FT%TZ)" >> "$log"
  IDP3="$bin" "$root/tools/publish_results.sh" "$sweep" "$name" "$command" \
    "$( [ -n "${WALL_FILE:-}" ] && cat "$WALL_FILE" )" >> "$log" 2>&1
done
echo "done $(date -u +%FT%TZ)" >> "$log"
