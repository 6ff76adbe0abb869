#!/usr/bin/env bash
# ACT on CPU, maq vs LeRobot/PyTorch side by side in one run. The machine is shared and noisy, so the three
# implementations run interleaved for several rounds and the table reports the median over rounds of
# each run's median; the ratio of maq to PyTorch is taken per round (the two ran back to back) and the table
# gives the median and range of those, which a host whose speed drifts by 2x over minutes (seen on a shared
# EPYC) moves far less than a ratio of medians taken from different rounds. Needs the reference venv
# (.venv-ref with lerobot, see README).
#   scripts/bench_act.sh [rounds] [iteration scale]
# Each run times N iterations after 2 warm-up ones: N = 10 (default inference), 4 (default training step at
# batch 8, the paper's), 40 (small inference), 16 (small training step), times the scale. (The MAQ overhead
# is the median of the pair ratios of all rounds pooled: with 4 pairs, a burst of load on the host once read
# +21 % for a small training step that 8 pairs put at -0.1 to +3 %, and the median of three rounds' single
# pairs of default training steps read +6.0 % where 10 pairs right after gave +0.4 %.) Then one ACT
# training run per implementation at the default geometry, batch 8, alone in its process, for the peak RSS.
# Prints the CPU, its vector features and both sides' thread counts beside the tables, and the training
# steps' phases (forward, backward, clipping, AdamW) side by side.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
scale=${2:-1}
threads=${BENCH_THREADS:-2}
export RAYON_NUM_THREADS=$threads BENCH_THREADS=$threads
cargo build --release -q --example bench_act
bin=target/release/examples/bench_act
py=.venv-ref/bin/python
rows=()
# Each result line with the round it ran in prepended.
run() { while read -r line; do rows+=("{\"round\": $round, ${line#\{}"); done < <("$@" 2>/dev/null | grep '^{'); }
for round in $(seq "$rounds"); do
  for spec in "default infer 1 10" "default train 8 4" "small infer 1 40" "small train 8 16"; do
    set -- $spec
    iters=$(( $4 * scale ))
    run $py scripts/bench_act_torch.py "$1" "$2" "$iters" "$3"
    # ACT and MAQ-ACT alternate iteration by iteration in one process (one line each).
    run $bin "$1" "$2" both "$iters" "$3"
  done
done
# Peak RSS of a default-geometry training run at batch 8: one model per process, 2 timed steps.
memory=()
while read -r line; do memory+=("$line"); done < <(
  $py scripts/bench_act_torch.py default train 2 8 2>/dev/null | grep '^{'
  $bin default train fixed 2 8 2>/dev/null | grep '^{')
features=$(grep -m1 '^flags' /proc/cpuinfo | tr ' ' '\n' | grep -xE 'avx2|avx512f|avx512_bf16|amx_tile|amx_bf16' | xargs)
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; features: ${features:-none of avx2/avx512f/amx}"
echo "maq threads (RAYON_NUM_THREADS): $threads; $rounds interleaved rounds, iteration scale $scale"
mkdir -p target && printf '%s\n' "${rows[@]}" "${memory[@]}" > target/bench_act.jsonl  # the raw rows, for a closer look
printf '%s\n' "${memory[@]}" | python3 -c '
import json, sys
rows = {r["impl"]: r for r in map(json.loads, filter(str.strip, sys.stdin))}
pt, mq = rows["pytorch"], rows["maq"]
threads, rss_pt, rss_mq = pt["threads"], pt["peak_rss_mib"], mq["peak_rss_mib"]
print(f"PyTorch threads (torch.get_num_threads): {threads}")
print()
print("| default geometry, training step, batch 8 | PyTorch | maq ACT | maq / PyTorch |")
print("| --- | --- | --- | --- |")
print(f"| peak RSS (MiB) | {rss_pt:.0f} | {rss_mq:.0f} | {rss_mq / rss_pt:.2f}x |")
print()
'
printf '%s\n' "${rows[@]}" | python3 -c '
import json, statistics, sys
rows = [json.loads(l) for l in sys.stdin if l.strip()]
key = lambda r: (r["config"], r["mode"], r["batch"])
rounds = sorted({r["round"] for r in rows})
def one(k, impl, queries, rnd, value=lambda r: r["median_ms"]):
    found = [r for r in rows if key(r) == k and r["impl"] == impl and r["queries"] == queries and r["round"] == rnd]
    if len(found) != 1:
        sys.exit(f"{len(found)} results of {impl} ({queries}) for {k} in round {rnd}: a run failed? raw rows: target/bench_act.jsonl")
    return value(found[0])
def per_round(k, value=lambda r: r["median_ms"]):
    """maq ACT over PyTorch in each round: (median, min, max)."""
    ratios = [one(k, "maq", "fixed", n, value) / one(k, "pytorch", "fixed", n, value) for n in rounds]
    return statistics.median(ratios), min(ratios), max(ratios)
ratio = lambda m, lo, hi: f"{m:.2f}x ({lo:.2f}-{hi:.2f})"
print("| config | mode | batch | PyTorch ms | maq ACT ms | maq / PyTorch, per round: median (range) | maq MAQ-ACT ms | MAQ overhead (pairs) | of which the query provider |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
for k in dict.fromkeys(key(r) for r in rows):
    med = lambda impl, q: statistics.median(one(k, impl, q, n) for n in rounds)
    pt, fx, mq = med("pytorch", "fixed"), med("maq", "fixed"), med("maq", "maq")
    # MAQ overhead: the median of every round'"'"'s pair ratios pooled (MAQ-ACT and ACT alternate in one
    # process, so each ratio compares neighbouring iterations, one in each order).
    pairs = [p for r in rows if key(r) == k for p in r.get("pair_ratios", [])]
    paired = statistics.median(pairs)
    # The router and mixture timed alone (forward, and backward in training) on the encoder memory, as a
    # share of ACT'"'"'s time: the part of the overhead the mixture itself costs.
    provider = statistics.median(r["provider_ms"] for r in rows if key(r) == k and "provider_ms" in r)
    print(f"| {k[0]} | {k[1]} | {k[2]} | {pt:.1f} | {fx:.1f} | {ratio(*per_round(k))} | {mq:.1f} | {100 * (paired - 1):+.1f}% ({len(pairs)}) | {100 * provider / fx:.1f}% |")
# Where a training step'"'"'s time goes: each phase'"'"'s median over rounds (ACT, the fixed query, on both sides).
print()
print("| config | training step phase | PyTorch ms | maq ACT ms | maq / PyTorch, per round: median (range) |")
print("| --- | --- | --- | --- | --- |")
for k in dict.fromkeys(key(r) for r in rows if r["mode"] == "train"):
    for phase in ["forward", "backward", "clip", "optimizer"]:
        value = lambda r: r["phases_ms"][phase]
        pt, fx = (statistics.median(one(k, impl, "fixed", n, value) for n in rounds) for impl in ["pytorch", "maq"])
        print(f"| {k[0]} | {phase} | {pt:.1f} | {fx:.1f} | {ratio(*per_round(k, value))} |")
'
