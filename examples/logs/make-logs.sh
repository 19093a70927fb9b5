#!/usr/bin/env bash
# Regenerate the example logs of examples/logs/ (see README.md there). Run from the repository root:
#
#     bash examples/logs/make-logs.sh             # the two simulations' run folders go to runs/ (git-ignored)
#     RUNS=/tmp/logruns bash examples/logs/make-logs.sh
#
# Each log is a simulated stand-in for a real arm's recording: rfac-bench identify simulates the identification
# experiment on the arm of examples/logs/arm.toml (the paper's rfac controller at 1 kHz on an optimised excitation,
# a 16-bit encoder), and --export-log writes what a slower logger would have recorded: every 5th sample (200 Hz),
# the joint angles, the motor currents and the reference, no velocities, 8 significant digits. The two logs differ
# only in the excitation (--seed 0 and 1: other random starts of the design), so the second one cross-validates
# the first. The logs exist already: remove them first (an export never overwrites a file). RFAC_BENCH selects the
# command (default: rfac-bench on the PATH, else the repository's .venv/bin/rfac-bench).
set -euo pipefail

RUNS="${RUNS:-runs}"
if [ -n "${RFAC_BENCH:-}" ]; then
    BENCH="$RFAC_BENCH"
elif command -v rfac-bench >/dev/null 2>&1; then
    BENCH=rfac-bench
else
    BENCH=.venv/bin/rfac-bench
fi
ENCODER=9.587379924285257e-05   # 2 pi / 2^16 rad: a 16-bit encoder
LOGGER=(--export-rate 200 --export-columns q i reference --export-digits 8)

run() { echo "+ $*" >&2; "$@" >/dev/null; }

run $BENCH identify --arm examples/logs/arm.toml --encoder-resolution $ENCODER --seed 0 --out "$RUNS/logs-sim" \
    --export-log examples/logs/arm-200hz.csv "${LOGGER[@]}"
run $BENCH identify --arm examples/logs/arm.toml --encoder-resolution $ENCODER --seed 1 --out "$RUNS/logs-sim-validation" \
    --export-log examples/logs/arm-200hz-validation.csv "${LOGGER[@]}"
