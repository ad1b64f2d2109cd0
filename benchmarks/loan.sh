#!/usr/bin/env bash
# Add runs to the paper matrix on a loaned many-core machine that has Python and PyTorch but
# nothing else, and no network (such as the device machines this project is sometimes lent).
#
#   benchmarks/loan.sh prepare             # here: pack .loan/ (wheels, beliefs, dataset; .gitignore has it)
#   benchmarks/loan.sh run 8 [SELECTION]   # there: pending runs, one per core, stopped cleanly at 8 minutes;
#                                          # the finished runs' JSONs are packed into $OUT/runs.tar.gz
#   benchmarks/loan.sh collect DIR         # here: add the runs in DIR/runs.tar.gz that the matrix lacks
#
# SELECTION is paper_matrix.py's run selection, by default `--phase 1 --settings 128` (the Δ128 rows,
# which no local job runs, so both machines never train the same run). What travels is the working
# tree plus .loan/ (name it in the loan's carry): about 55 MB for HalfCheetah, the dataset being most
# of it. A run still going at the stop keeps its segment under .loan/agents, on that machine only: a
# second call while the machine is warm resumes it; after that it is lost (segments are too large to
# bring back), and the run starts over wherever it runs next.
set -euo pipefail
cd "$(dirname "$0")/.."
ENV_SLUG=${ENV_SLUG:-halfcheetah-v5}
DATASET=${DATASET:-sb3-dfbt/halfcheetah-mixed-v0}
# The packages the loaned image lacks, at the versions this checkout is tested with.
PACKAGES="gymnasium stable-baselines3 minari mujoco mujoco-core glfw farama-notifications optuna colorlog"

prepare() {
    local py=${PYTHON:-.venv/bin/python} version=${LOAN_PYTHON:-3.12} specs=()
    for p in $PACKAGES; do specs+=("$p==$($py -m pip show "$p" | sed -n 's/^Version: //p')"); done
    rm -rf .loan && mkdir -p .loan/wheels .loan/beliefs
    $py -m pip download -q --no-deps --only-binary=:all: --python-version "$version" --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 -d .loan/wheels "${specs[@]}"
    cp benchmarks/results/paper_matrix/"$ENV_SLUG"/*.pt .loan/beliefs/
    tar czf .loan/minari.tar.gz -C benchmarks/data/minari "$DATASET" "$(dirname "$DATASET")/namespace_metadata.json"
    du -sh .loan
    echo "carry .loan; run: benchmarks/loan.sh run 8"
}

run() {
    local minutes=${1:?minutes to run for}
    shift
    local selection=("$@")
    [ ${#selection[@]} -gt 0 ] || selection=(--phase 1 --settings 128)
    : "${OUT:?OUT, the folder whose files come back, is not set}"
    python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .loan/wheels/*.whl
    export PYTHONPATH=/tmp/site:$PWD OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
    mkdir -p .loan/minari .loan/results .loan/agents
    tar xzf .loan/minari.tar.gz -C .loan/minari
    cp -r benchmarks/results/paper_matrix/. .loan/results/
    cp .loan/beliefs/*.pt .loan/results/"$ENV_SLUG"/
    touch .loan/started
    python3 benchmarks/paper_matrix.py "${selection[@]}" --workers "$(nproc)" --stop-after "$minutes" \
        --results .loan/results --agents .loan/agents --data-root .loan/minari 2>&1 | tee "$OUT/log.txt" | tail -40
    # Only the runs this call finished: the matrix's own JSONs came with the working tree.
    (cd .loan/results && find . -path '*/agents/*.json' -newer ../started -print0 | tar czf "$OUT/runs.tar.gz" --null -T -)
    echo "runs back: $(tar tzf "$OUT/runs.tar.gz" | grep -c json || true)"
}

collect() {
    local dir=${1:?the folder the files of the loan came back in}
    local tmp
    tmp=$(mktemp -d)
    tar xzf "$dir/runs.tar.gz" -C "$tmp"
    local added=0
    while IFS= read -r -d '' f; do
        local target=benchmarks/results/paper_matrix/${f#"$tmp"/}
        if [ -e "$target" ]; then
            echo "kept ours: $target"
        else
            mkdir -p "$(dirname "$target")" && cp "$f" "$target" && added=$((added + 1))
        fi
    done < <(find "$tmp" -name '*.json' -print0)
    rm -rf "$tmp"
    echo "added $added runs; rebuild the tables: python benchmarks/paper_matrix.py --phase 1 2 --tables"
}

case ${1:-} in
prepare) prepare ;;
run) shift && run "$@" ;;
collect) shift && collect "$@" ;;
*) sed -n '2,16p' "$0" && exit 2 ;;
esac
