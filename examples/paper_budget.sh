#!/usr/bin/env bash
# Table I at the authors' budget (issue 22): hiem-reproduce --budget paper --recipe paper, in the issue's order,
# resumable. Run it in the background and run it again after any interruption: finished rows are skipped and the
# running one resumes from its last checkpoint (exactly, with the serial learner).
#
#   nohup bash examples/paper_budget.sh > runs/paper_budget.log 2>&1 &
#   bash examples/paper_budget.sh --publish     # copy the curves and results into docs/ (to commit as it grows)
#   bash examples/paper_budget.sh --pack        # --publish, and pack the run's state into $STATE (to commit)
#   bash examples/paper_budget.sh --unpack      # only the unpacking that starting the run does (below)
#   pkill -TERM -f "hiem-reproduce --budget paper"   # pause it (a background job ignores Ctrl-C's SIGINT); start
#                                                    # it again to resume from its last checkpoint (every 1M frames)
#
# A session's machine may be new, with an empty run folder: when $OUT holds no run yet and $STATE exists, the
# run starts by unpacking it, so the same command resumes on any machine from the last packed checkpoint. The
# pack keeps each run's latest checkpoint only (with its replay buffer, about 10 MB once compressed).
#
# OUT (default runs/paper_budget) is the run folder, DOCS (default docs) where --publish copies to;
# LEARNER="--concurrent-learner" puts the updates in a second process (what stays exact then:
# docs/training.md, "Checkpoints and resume").
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/paper_budget}
LEARNER=${LEARNER---concurrent-learner}
DOCS=${DOCS:-docs}
STATE=${STATE:-$DOCS/table1_paper_budget/run_state.tar.gz}

publish() {
    mkdir -p "$DOCS/table1_paper_budget"
    if [ -f "$OUT/results.json" ]; then cp "$OUT/results.json" "$DOCS/table1_paper_budget.json"; fi
    # one JSON line per learning-curve point (SR, SPL, frames, episodes, wall time) of every run so far
    find "$OUT" -name curve.jsonl -size +0 | sort | while read -r f; do  # a run without a point yet: nothing
        name=$(dirname "${f#"$OUT"/}" | tr '/' '_')
        published="$DOCS/table1_paper_budget/$name.jsonl"
        # a run started again (a new machine without the packed state) is the same run: keep a longer curve
        if [ ! -f "$published" ] || [ "$(wc -l < "$f")" -ge "$(wc -l < "$published")" ]; then
            cp "$f" "$published"
        fi
        # the run's final result, once it has one
        if [ -f "$(dirname "$f")/result.json" ]; then
            cp "$(dirname "$f")/result.json" "$DOCS/table1_paper_budget/$name.result.json"
        fi
    done
    ls "$DOCS/table1_paper_budget"
}

pack() {
    publish
    # a checkpoint save beside the pack may remove the checkpoint being read: then read the new one
    for _ in 1 2 3; do
        if pack_once; then ls -l "$STATE"; return 0; fi
        sleep 5
    done
    echo "pack failed: $OUT kept changing" >&2
    return 1
}

pack_once() {
    local list ok=0
    list=$(mktemp)
    # every file but the checkpoints, then each run's latest checkpoint
    (cd "$OUT" && find . -path '*/checkpoints' -prune -o -type f -print) > "$list"
    while read -r pointer; do
        dir=$(dirname "${pointer#"$OUT"/}")
        name=$(python3 -c 'import json, sys; print(json.load(open(sys.argv[1]))["checkpoint"])' "$pointer")
        echo "./$dir/latest.json" >> "$list"
        (cd "$OUT" && find "./$dir/$name" -type f) >> "$list"
    done < <(find "$OUT" -path '*/checkpoints/latest.json')
    tar -czf "$STATE.tmp" -C "$OUT" -T "$list" 2>/dev/null && mv "$STATE.tmp" "$STATE" || ok=1
    rm -f "$list" "$STATE.tmp"
    return $ok
}

unpack() {
    if [ ! -f "$OUT/settings.json" ] && [ -f "$STATE" ]; then
        mkdir -p "$OUT"
        tar -xzf "$STATE" -C "$OUT"
        echo "unpacked $STATE into $OUT"
    fi
}

if [ "${1:-}" = "--publish" ]; then publish; exit 0; fi
if [ "${1:-}" = "--pack" ]; then pack; exit 0; fi
if [ "${1:-}" = "--unpack" ]; then unpack; exit 0; fi

run() { hiem-reproduce --budget paper --recipe paper --out "$OUT" --resume $LEARNER "$@"; }
unpack
mkdir -p "$OUT"
run --seeds 0 --methods proxy,h-dqn,hiem     # seed 0 first: the proxy stage, h-DQN, then HIEM
run --seeds 0 --methods hiem-low             # then HIEM-low
# then seeds 1 and 2, each seed's HIEM as soon as its stages allow (a second HIEM seed is what the bar needs first)
run --seeds 1 --methods proxy,h-dqn,hiem
run --seeds 2 --methods proxy,h-dqn,hiem
run --seeds 1,2 --methods hiem-low
# DQN last: SB3's DQN learns in the acting process (1,500 frames/s on the Zen 1 VM when it pooled the raw maps in
# every forward; 1.85x that on the pooled maps now), and its 300,000 episodes of up to 500 frames are ~100M frames
# a seed (the HIEM rows: 25-60M)
run --seeds 0,1,2 --methods dqn
publish
