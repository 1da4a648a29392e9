#!/usr/bin/env bash
# The GPU path's check, ready for the day a GPU machine is lent (#16 goal 6).
#
# The GPU machine has no Rust toolchain and no network, so the check comes in halves:
#
#   bench/gpu_check.sh build [DIR]        here: `cargo build --release --features cuda` (in
#                                         $CARGO_TARGET_DIR, default target/cuda), the binary
#                                         stripped and gzipped into DIR/idp3.gz (default .gpu,
#                                         git-ignored; 71 MB stripped, 18 MB gzipped: a device run
#                                         carries at most 64 MiB) to travel with the working tree
#   bench/gpu_check.sh run [DIR] [OUT]    on the GPU machine: DIR/idp3 on the GPU, with the PyTorch
#                                         peer on the same card; every result into OUT (default
#                                         $OUT, else gpu-check-out)
#   bench/gpu_check.sh selftest BIN [OUT] here, without a GPU: the run half with BIN on the CPU at
#                                         the smallest sizes, so a typo in an argument fails here
#                                         and not in the GPU's minutes (CI runs it)
#
# The run half, each step under its own time limit so that one hang cannot spend the lease:
#   1. nvidia-smi (the card and driver);
#   2. `idp3 bench policy --device cuda`: iDP3 at the paper's sizes (batch 64) and DP3 at its own,
#      training samples/s and batch-1 inference, PyTorch on the same card in the same run;
#   3. a 200-step iDP3 training on the GPU from a two-round demonstration made on the CPU, then
#      one short evaluation episode with the trained policy on the GPU.
# The whole run keeps within GPU_CHECK_BUDGET_S (default 540 s: a device command may run 600 s).
# It ends by printing a one-line summary per step; `status.txt` in OUT says which steps passed.
set -uo pipefail

mode=${1:-}
here=$(cd "$(dirname "$0")/.." && pwd)

die() {
    echo "gpu_check: $*" >&2
    exit 2
}

build() {
    local dir=${1:-.gpu}
    cd "$here" || die "cannot enter $here"
    # Its own target directory: switching features in target/ would rebuild everything twice.
    local target=${CARGO_TARGET_DIR:-target/cuda}
    CARGO_TARGET_DIR=$target cargo build --release --features cuda ||
        die "cargo build --release --features cuda failed"
    mkdir -p "$dir" || die "cannot create $dir"
    local tmp="$dir/idp3.stripped"
    strip -o "$tmp" "$target/release/idp3" 2>/dev/null || cp "$target/release/idp3" "$tmp" ||
        die "cannot copy the binary into $dir"
    gzip -9 -c "$tmp" >"$dir/idp3.gz" || die "cannot compress the binary into $dir"
    rm -f "$tmp"
    git rev-parse HEAD >"$dir/commit" 2>/dev/null || true
    local size
    size=$(du -m "$dir/idp3.gz" | cut -f1)
    echo "gpu_check: $dir/idp3.gz (${size} MiB, commit $(cat "$dir/commit" 2>/dev/null)) built with --features cuda"
    echo "gpu_check: add '$dir' to .git/info/exclude, name it in the device run's carry, and run: bench/gpu_check.sh run $dir"
}

# step NAME LIMIT_S COMMAND...: runs COMMAND with its output in $out/NAME.log, records the verdict.
# A step gets at most what is left of the whole check's budget ($budget seconds).
step() {
    local name=$1 limit=$2
    shift 2
    local left=$((budget - SECONDS))
    if [ "$left" -lt 10 ]; then
        echo "gpu_check: [$name] skipped: the ${budget} s budget is spent" | tee -a "$out/status.txt"
        return 1
    fi
    [ "$limit" -gt "$left" ] && limit=$left
    local t0=$SECONDS
    echo "gpu_check: [$name] $*" | tee -a "$out/status.txt"
    timeout "$limit" "$@" >"$out/$name.log" 2>&1
    local rc=$?
    local verdict=passed
    [ "$rc" -eq 124 ] && verdict="timed out after ${limit} s"
    [ "$rc" -ne 0 ] && [ "$rc" -ne 124 ] && verdict="failed (exit $rc)"
    echo "gpu_check: [$name] $verdict in $((SECONDS - t0)) s" | tee -a "$out/status.txt"
    [ "$rc" -eq 0 ] || tail -n 20 "$out/$name.log" >&2
    return "$rc"
}

# bench_json NAME ARGS...: `idp3 bench policy ARGS --json`, the JSON kept as NAME.json.
bench_json() {
    local name=$1
    shift
    step "$name" "$limit_bench" "$bin" bench policy "$@" --json &&
        sed -n '/^{/,/^}/p' "$out/$name.log" >"$out/$name.json"
}

run_checks() {
    local device=$1
    mkdir -p "$out" || die "cannot create $out"
    : >"$out/status.txt"
    [ -x "$bin" ] || die "$bin is not an executable (run: bench/gpu_check.sh build)"
    local failed=0
    if [ "$device" = cuda ]; then
        step nvidia_smi 30 nvidia-smi || failed=1
        bench_json bench_idp3_paper --device cuda --method idp3 --profile paper --batch 64 --iters 5 || failed=1
        bench_json bench_dp3 --device cuda --method dp3 --profile dp3 --batch 128 --iters 5 || failed=1
    else
        bench_json bench_idp3_cpu --device cpu --method idp3 --profile cpu --batch 4 --iters 1 || failed=1
    fi
    local work=$out/work
    rm -rf "$work"
    step demos 90 "$bin" demos --demos 1 --rounds 2 --out "$work/demos" --json || failed=1
    step train "$limit_train" "$bin" train --device "$device" --profile "$profile" --demos "$work/demos" \
        --out "$work/run" --steps "$train_steps" --batch-size "$train_batch" || failed=1
    step eval 90 "$bin" eval --device "$device" --checkpoint "$work/run" --episodes 1 --steps "$eval_steps" \
        --out "$work/eval" --json || failed=1
    # What comes back from a device run is at most 8 files: keep the results, not the run's weights.
    [ -f "$work/run/metrics.jsonl" ] && cp "$work/run/metrics.jsonl" "$out/train_metrics.jsonl"
    rm -rf "$work"
    echo "gpu_check: summary"
    grep -E "\] (passed|failed|timed out|skipped)" "$out/status.txt"
    for f in "$out"/bench_*.json; do
        [ -f "$f" ] || continue
        python3 - "$f" <<'EOF' || true
import json, sys
b = json.load(open(sys.argv[1]))
t = b.get("torch", {})
print(f"{sys.argv[1].rsplit('/', 1)[-1]}: {b['method']} {b['profile']} on {b['device']}: "
      f"{b['train_samples_per_s']:.1f} train samples/s, {b['infer_ms']:.1f} ms inference; "
      f"PyTorch ({t.get('device_name', t.get('reason', '-'))}): "
      f"{b.get('torch_train_samples_per_s', float('nan')):.1f} samples/s, "
      f"{b.get('torch_infer_ms', float('nan')):.1f} ms; ratios {b.get('train_ratio')} / {b.get('infer_ratio')}")
EOF
    done
    return "$failed"
}

case "$mode" in
build)
    build "${2:-.gpu}"
    ;;
run)
    dir=${2:-.gpu}
    out=${3:-${OUT:-gpu-check-out}}
    [ -f "$dir/idp3.gz" ] || die "$dir/idp3.gz is missing (run: bench/gpu_check.sh build)"
    bin=$(mktemp -d)/idp3
    gunzip -c "$dir/idp3.gz" >"$bin" && chmod +x "$bin" || die "cannot unpack $dir/idp3.gz"
    profile=paper train_steps=200 train_batch=64 eval_steps=200
    # The device runs one command for at most 600 s; leave the transfers their share.
    budget=${GPU_CHECK_BUDGET_S:-540} limit_bench=150 limit_train=180
    run_checks cuda
    ;;
selftest)
    [ -n "${2:-}" ] || die "usage: bench/gpu_check.sh selftest BIN [OUT]"
    bin=$2
    out=${3:-$(mktemp -d)}
    profile=cpu train_steps=2 train_batch=4 eval_steps=20
    budget=${GPU_CHECK_BUDGET_S:-900} limit_bench=300 limit_train=300
    run_checks cpu
    ;;
*)
    die "usage: bench/gpu_check.sh build [DIR] | run [DIR] [OUT] | selftest BIN [OUT]"
    ;;
esac
