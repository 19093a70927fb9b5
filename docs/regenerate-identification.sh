#!/usr/bin/env bash
# Regenerate the generated tables of docs/identification.md and docs/identify-your-arm.md: every `rfac-bench
# identify` and `rfac-bench compare` run the pages quote, one at a time, then `rfac-bench report ... --docs docs`
# (which rewrites only the marked blocks). Run from the repository root:
#
#     bash docs/regenerate-identification.sh            # runs into runs/ (git-ignored)
#     RUNS=/tmp/idruns bash docs/regenerate-identification.sh
#
# The run folders must not exist yet (identify refuses a folder that already holds a run): remove them, or choose
# another RUNS. The policy labels of the "Identify, then control" tables contain the model paths, so RUNS=runs
# gives the labels the page shows. RFAC_BENCH selects the command (default: rfac-bench on the PATH, else the
# repository's .venv/bin/rfac-bench).
set -euo pipefail

RUNS="${RUNS:-runs}"
if [ -n "${RFAC_BENCH:-}" ]; then
    BENCH="$RFAC_BENCH"
elif command -v rfac-bench >/dev/null 2>&1; then
    BENCH=rfac-bench
else
    BENCH=.venv/bin/rfac-bench
fi
M="phi_ls phi_base phi_lag_ls phi_lag_base torque_ls torque_tls torque_base torque_iv"
FOLDERS="id id-noisy id-control id-control-noisy acc-default acc-noisy acc-order2 acc-noisy-order2 acc-heavy
acc-light-fourier acc-light-current acc-fourier acc-noisy-fourier log-sim-1khz log-1khz log-sim-200hz log-200hz
log-sim-200hz-qd log-200hz-qd log-sim-4khz log-4khz log-4khz-dec log-example ex-control logs"
for f in $FOLDERS; do
    if [ -e "$RUNS/$f" ]; then
        echo "regenerate-identification: $RUNS/$f exists; remove it or set RUNS to another folder" >&2
        exit 2
    fi
done

# the two arm files of the page (section "Arm files"), under the names the accuracy table shows
ARMS="$RUNS/arms"
mkdir -p "$ARMS"
cat > "$ARMS/long-light.toml" <<'TOML'
l1 = 0.35
l2 = 0.2
m1 = 0.9
m2 = 0.3
c1 = 0.2
c2 = 0.08
I1 = 0.01
I2 = 0.002
rotor_inertia1 = 5e-5
rotor_inertia2 = 3e-5
viscous1 = 0.004
viscous2 = 0.002
TOML
cat > "$ARMS/heavy-payload.toml" <<'TOML'
[arm]
l1 = 0.3
l2 = 0.3
m1 = 2.0
m2 = 1.2
c1 = 0.15
c2 = 0.16
I1 = 0.02
I2 = 0.01
gear_ratio1 = 80
gear_ratio2 = 60
rotor_inertia1 = 1e-4
rotor_inertia2 = 6e-5
viscous1 = 0.02
viscous2 = 0.01
payload = 0.3
i_max1 = 6.0
i_max2 = 5.0
TOML

run() { echo "+ $*" >&2; "$@" >/dev/null; }

# Table I and the experiment block
run $BENCH identify --out "$RUNS/id"
# Accuracy across settings
run $BENCH identify --methods $M --out "$RUNS/acc-default"
run $BENCH identify --methods $M --scenario paper-noisy --out "$RUNS/acc-noisy"
run $BENCH identify --methods $M --order 2 --out "$RUNS/acc-order2"
run $BENCH identify --methods $M --scenario paper-noisy --order 2 --out "$RUNS/acc-noisy-order2"
run $BENCH identify --methods $M --arm "$ARMS/heavy-payload.toml" --out "$RUNS/acc-heavy"
run $BENCH identify --methods $M --arm "$ARMS/long-light.toml" --excitation fourier --out "$RUNS/acc-light-fourier"
run $BENCH identify --methods $M --arm "$ARMS/long-light.toml" --current-fraction 0.95 --out "$RUNS/acc-light-current"
run $BENCH identify --methods $M --excitation fourier --out "$RUNS/acc-fourier"
run $BENCH identify --methods $M --scenario paper-noisy --excitation fourier --out "$RUNS/acc-noisy-fourier"
# Identify, then control
run $BENCH compare --policies ctc:model=true ctc "ctc:model=$RUNS/id/params/torque_base.json" \
    "ctc:model=$RUNS/id/params/phi_lag_base.json" "ctc:model=$RUNS/id/params/phi_ls.json" rfac rfac:order=2 \
    --no-plots --quiet --out "$RUNS/id-control"
run $BENCH identify --scenario paper-noisy --out "$RUNS/id-noisy"
run $BENCH compare --scenario paper-noisy --policies ctc:model=true ctc \
    "ctc:model=$RUNS/id-noisy/params/torque_base.json" "ctc:model=$RUNS/id-noisy/params/phi_lag_base.json" \
    "ctc:model=$RUNS/id-noisy/params/phi_ls.json" rfac rfac:order=2 --no-plots --quiet --out "$RUNS/id-control-noisy"

# From a recorded log (identification.md) and Identify your arm: the default arm at 1 kHz and 4 kHz written as logs
# (every column; currents and the reference only; 200 Hz), identified back with --data, and the shipped example log
cat > "$ARMS/4khz.toml" <<'TOML'
name = "default-4khz"
description = "the paper scenario controlled at 4 kHz"
base = "paper"

[env]
dt = 0.00025
TOML
mkdir -p "$RUNS/logs"
L="phi_ls phi_wls phi_tls phi_base phi_lag_ls phi_lag_base torque_ls torque_wls torque_base torque_iv torque_phys"
run $BENCH identify --methods $L --out "$RUNS/log-sim-1khz" --export-log "$RUNS/logs/default-1khz.csv"
run $BENCH identify --data "$RUNS/logs/default-1khz.csv" --out "$RUNS/log-1khz"
run $BENCH identify --methods $L --out "$RUNS/log-sim-200hz" --export-log "$RUNS/logs/default-200hz-currents.csv" \
    --export-rate 200 --export-columns q i reference
run $BENCH identify --data "$RUNS/logs/default-200hz-currents.csv" --out "$RUNS/log-200hz"
run $BENCH identify --methods $L --out "$RUNS/log-sim-200hz-qd" --export-log "$RUNS/logs/default-200hz.csv" \
    --export-rate 200 --export-columns q qd i reference
run $BENCH identify --data "$RUNS/logs/default-200hz.csv" --out "$RUNS/log-200hz-qd"
run $BENCH identify --scenario "$ARMS/4khz.toml" --methods $L --out "$RUNS/log-sim-4khz" \
    --export-log "$RUNS/logs/default-4khz-currents.csv" --export-columns q i reference
run $BENCH identify --data "$RUNS/logs/default-4khz-currents.csv" --out "$RUNS/log-4khz"
run $BENCH identify --data "$RUNS/logs/default-4khz-currents.csv" --decimate 20 --out "$RUNS/log-4khz-dec"
run $BENCH identify --data examples/logs/arm-200hz.csv --arm examples/logs/arm.toml \
    --validate examples/logs/arm-200hz-validation.csv --out "$RUNS/log-example"
run $BENCH compare --scenario examples/logs/arm.toml --policies ctc "ctc:model=$RUNS/log-example/params/torque_base.json" \
    ctc:model=true rfac --no-plots --quiet --out "$RUNS/ex-control"

# the page's tables (identification.md and identify-your-arm.md)
$BENCH report "$RUNS/id" id-control="$RUNS/id-control" id-control-noisy="$RUNS/id-control-noisy" \
    acc-default="$RUNS/acc-default" acc-noisy="$RUNS/acc-noisy" acc-order2="$RUNS/acc-order2" \
    acc-noisy-order2="$RUNS/acc-noisy-order2" acc-heavy="$RUNS/acc-heavy" \
    acc-light-fourier="$RUNS/acc-light-fourier" acc-light-current="$RUNS/acc-light-current" \
    acc-fourier="$RUNS/acc-fourier" acc-noisy-fourier="$RUNS/acc-noisy-fourier" \
    log-sim-1khz="$RUNS/log-sim-1khz" log-1khz="$RUNS/log-1khz" log-sim-4khz="$RUNS/log-sim-4khz" \
    log-4khz="$RUNS/log-4khz" log-4khz-dec="$RUNS/log-4khz-dec" log-200hz-qd="$RUNS/log-200hz-qd" \
    log-200hz="$RUNS/log-200hz" log-example="$RUNS/log-example" ex-control="$RUNS/ex-control" --docs docs
