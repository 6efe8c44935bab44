#!/usr/bin/env bash
# Table I at the authors' budget (issue 22): hiem-reproduce --budget paper --recipe paper, in the issue's order,
# resumable. Run it in the background and run it again after any interruption: finished rows are skipped and the
# running one resumes from its last checkpoint (exactly, with the serial learner).
#
#   nohup bash examples/paper_budget.sh > runs/paper_budget.log 2>&1 &
#   bash examples/paper_budget.sh --publish     # copy the curves and results into docs/ (to commit as it grows)
#
# OUT (default runs/paper_budget) is the run folder; LEARNER="--concurrent-learner" puts the updates in a second
# process (what stays exact then: docs/training.md, "Checkpoints and resume").
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/paper_budget}
LEARNER=${LEARNER---concurrent-learner}

publish() {
    mkdir -p docs/table1_paper_budget
    [ -f "$OUT/results.json" ] && cp "$OUT/results.json" docs/table1_paper_budget.json
    # one JSON line per learning-curve point (SR, SPL, frames, episodes, wall time) of every run so far
    find "$OUT" -name curve.jsonl | sort | while read -r f; do
        name=$(dirname "${f#"$OUT"/}" | tr '/' '_')
        cp "$f" "docs/table1_paper_budget/$name.jsonl"
        # the run's final result, once it has one
        [ -f "$(dirname "$f")/result.json" ] && cp "$(dirname "$f")/result.json" "docs/table1_paper_budget/$name.result.json"
    done
    ls docs/table1_paper_budget
}

if [ "${1:-}" = "--publish" ]; then publish; exit 0; fi

run() { hiem-reproduce --budget paper --recipe paper --out "$OUT" --resume $LEARNER "$@"; }
mkdir -p "$OUT"
run --seeds 0 --methods proxy,h-dqn,hiem     # seed 0 first: the proxy stage, h-DQN, then HIEM
run --seeds 0 --methods hiem-low,dqn         # then HIEM-low and DQN
run --seeds 1,2 --methods proxy,h-dqn,hiem,hiem-low,dqn
publish
