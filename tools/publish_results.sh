#!/usr/bin/env bash
# Copies a sweep's small, finished files into results/<name>/ so they can be committed: the plan,
# every finished cell's cell.json and result.json (a fresh clone resumes from them: copy the
# directory out of the repository and run the same sweep into it), the report, results.csv and
# .json, the charts, and RUN.md with the command, the commit, the machine and the wall time.
#
#   tools/publish_results.sh SWEEP_DIR NAME "COMMAND" [WALL_TIME]
#
# The stage cache (demonstrations, trained policies) and the per-episode recordings stay behind.
set -euo pipefail
sweep="${1:?usage: publish_results.sh SWEEP_DIR NAME COMMAND [WALL_TIME]}"
name="${2:?name}"
command="${3:?command}"
wall="${4:-}"
root="$(cd "$(dirname "$0")/.." && pwd)"
out="$root/results/$name"
test -f "$sweep/plan.json" || { echo "$sweep has no plan.json: not a sweep directory" >&2; exit 1; }
bin="${IDP3:-$root/target/release/idp3}"
"$bin" sweep collect "$sweep" >/dev/null
mkdir -p "$out/cells" "$out/charts"
cp "$sweep/plan.json" "$sweep/cells.jsonl" "$sweep/report.md" "$sweep/results.csv" \
  "$sweep/results.json" "$out/"
cp "$sweep"/charts/*.png "$out/charts/"
for cell in "$sweep"/cells/*/; do
  if [ -f "$cell/result.json" ]; then
    dest="$out/cells/$(basename "$cell")"
    mkdir -p "$dest"
    cp "$cell/cell.json" "$cell/result.json" "$dest/"
  fi
done
finished=$(find "$out/cells" -name result.json | wc -l)
planned=$(wc -l < "$sweep/cells.jsonl")
{
  echo "# How these results were made"
  echo
  echo "- command: \`$command\`"
  # The source of the binary that ran the cells: IDP3_COMMIT when a pinned binary is older
  # than the checkout (tools/run_cells.sh passes it through), else the checkout's HEAD.
  echo "- commit: ${IDP3_COMMIT:-$(git -C "$root" rev-parse HEAD)}"
  echo "- machine: $(lscpu | sed -n 's/^Model name: *//p'), $(nproc) cores"
  echo "- published: $(date -u +%Y-%m-%dT%H:%MZ), $finished of $planned cells finished"
  [ -n "$wall" ] && echo "- wall time so far: $wall"
  echo
  echo "To resume on another machine: copy this directory out of the repository (the sweep writes"
  echo "its stage cache beside the cells) and run the command with \`--out\` pointing at the copy;"
  echo "finished cells are kept, the rest run."
} > "$out/RUN.md"
echo "published $finished of $planned cells to $out"
