#!/usr/bin/env bash
# Regenerate every generated table of README.md and docs/ from fresh runs, then copy the README's figures.
# Run from the repository root (well over half an hour on two cores; the verdict alone about 20 minutes):
#
#     bash docs/regenerate.sh                 # runs into runs/ (git-ignored)
#     RUNS=/tmp/docruns bash docs/regenerate.sh
#     PARTS="compare perf" bash docs/regenerate.sh    # only some parts: compare perf soak identification sweeps verdict
#                                                     # (verdict: tune, robustness and verdict, about 20 minutes)
#     PARTS=residual bash docs/regenerate.sh          # not by default (about 1 hour): residual RL against the tuned
#                                                     # baselines; needs $RUNS/tune from the verdict part
#
# The sweeps part needs the sweep extra (pip install -e ".[sweep]", included in ".[test]").
#
# The run folders must not exist yet (compare, identify and soak refuse a folder that already holds a run): remove
# them, or choose another RUNS. RFAC_BENCH selects the command (default: rfac-bench on the PATH, else the
# repository's .venv/bin/rfac-bench). `rfac-bench report ... --check` afterwards exits 0 when every page is current.
set -euo pipefail

RUNS="${RUNS:-runs}"
PARTS="${PARTS:-compare perf soak identification sweeps verdict}"
if [ -n "${RFAC_BENCH:-}" ]; then
    BENCH="$RFAC_BENCH"
elif command -v rfac-bench >/dev/null 2>&1; then
    BENCH=rfac-bench
else
    BENCH=.venv/bin/rfac-bench
fi
PYTHON="${PYTHON:-$(dirname "$(command -v "$BENCH")")/python}"
run() { echo "+ $*" >&2; "$@" >/dev/null; }
has() { case " $PARTS " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }

if has compare; then
    for f in paper unmodeled paper-noisy anti-windup; do
        if [ -e "$RUNS/$f" ]; then echo "regenerate: $RUNS/$f exists; remove it or set RUNS" >&2; exit 2; fi
    done
    run $BENCH compare --quiet --out "$RUNS/paper"
    run $BENCH compare --quiet --scenario unmodeled --no-plots --out "$RUNS/unmodeled"
    run $BENCH compare --quiet --scenario paper-noisy --seeds 3 --jobs 2 --no-plots --out "$RUNS/paper-noisy"
    run $BENCH compare --quiet --policies rfac rfac:anti_windup=false --no-plots --out "$RUNS/anti-windup"
    $BENCH report "$RUNS/paper" "$RUNS/unmodeled" "$RUNS/paper-noisy" anti-windup="$RUNS/anti-windup" --docs docs
    for fig in fig9_paths fig8_phi_tilde_joint1 rfac_fig4-7; do
        cp "$RUNS/paper/figures/$fig.png" docs/img/
    done
fi
if has perf; then
    mkdir -p "$RUNS/perf"
    run $BENCH perf --json "$RUNS/perf/perf.json"
    $BENCH report "$RUNS/perf" --docs docs
fi
if has soak; then
    run $BENCH soak --quiet --out "$RUNS/soak"
    $BENCH report "$RUNS/soak" --docs docs/controllers.md
fi
if has identification; then
    RUNS="$RUNS" RFAC_BENCH="$BENCH" bash docs/regenerate-identification.sh
fi
if has sweeps; then
    for f in sweep-rfac-gains sweep-nominal-robustness sweep-identification; do
        if [ -e "$RUNS/$f" ]; then echo "regenerate: $RUNS/$f exists; remove it or set RUNS" >&2; exit 2; fi
        run $BENCH sweep "examples/$f.toml" --out "$RUNS/$f" --jobs 2 --no-progress
        for fig in "$RUNS/$f"/figures/*.png; do
            cp "$fig" "docs/img/$f-$(basename "$fig" | sed 's/^[0-9]*-//')"
        done
    done
    mkdir -p "$RUNS/sweep-bench"
    run "$PYTHON" -m eval.sweep.bench --jobs 2 --duration 10 --out "$RUNS/sweep-bench/sweep-bench.json"
    $BENCH report "$RUNS/sweep-rfac-gains" "$RUNS/sweep-nominal-robustness" "$RUNS/sweep-identification" \
        "$RUNS/sweep-bench" --docs docs/sweeps.md
fi
if has verdict; then
    for f in tune robustness verdict; do
        if [ -e "$RUNS/$f" ]; then echo "regenerate: $RUNS/$f exists; remove it or set RUNS" >&2; exit 2; fi
    done
    run $BENCH tune all --suite tune --budget 100 --out "$RUNS/tune" --jobs 2 --engine process --no-progress
    run $BENCH robustness --tuned "$RUNS/tune" --out "$RUNS/robustness" --jobs 2 --engine process --no-progress
    run $BENCH verdict --tuned "$RUNS/tune" --suite test --robustness "$RUNS/robustness" --out "$RUNS/verdict" \
        --jobs 2 --engine process --no-progress
    cp "$RUNS/verdict/pareto-chatter.png" "$RUNS/verdict/pareto-peak.png" docs/img/
    cp "$RUNS/robustness/figures/action-delay.png" docs/img/robustness-action-delay.png
    cp "$RUNS/robustness/figures/velocity-noise.png" docs/img/robustness-velocity-noise.png
    $BENCH report "$RUNS/tune" "$RUNS/verdict" --docs docs
    $BENCH report "$RUNS/robustness" --docs docs/robustness.md
fi
if has residual; then
    if [ -e "$RUNS/residual-verdict" ]; then echo "regenerate: $RUNS/residual-verdict exists; remove it or set RUNS" >&2; exit 2; fi
    if [ ! -f "$RUNS/tune/tune.json" ]; then echo "regenerate: the residual part needs $RUNS/tune (PARTS=verdict)" >&2; exit 2; fi
    run $BENCH residual-verdict --tuned "$RUNS/tune" --out "$RUNS/residual-verdict" --timesteps 50000 --jobs 2
    $BENCH report "$RUNS/residual-verdict" --docs docs/residual-rl.md
fi
