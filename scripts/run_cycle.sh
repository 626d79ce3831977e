#!/usr/bin/env bash
# One drive cycle through the ROS 2 nodes (profile, plant, estimator, controller,
# energy_monitor), in lock-step simulated time. See --help.
set -euo pipefail
# USR1 and USR2 mean nothing here: ignored from the start (no trap: see the run's timeout)
trap '' USR1 USR2

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# the accepted names, from the one list (ibev_msgs_py.catalogue: standard library only, so
# read from the source tree; the venv may not exist yet)
CATALOGUE_PY="$ROOT/.venv/bin/python"; [ -x "$CATALOGUE_PY" ] || CATALOGUE_PY="${PYTHON:-python3}"
{ read -r -a MODELS; read -r -a ESTIMATORS; read -r -a CONTROLLERS
  read -r DEFAULT_ESTIMATOR DEFAULT_CONTROLLER PAPER_ESTIMATOR PAPER_CONTROLLER; } < <(PYTHONPATH="$ROOT/ibev_msgs_py" "$CATALOGUE_PY" -c 'from ibev_msgs_py import catalogue as c; print(*c.MODEL_NAMES); print(*c.RUN_ESTIMATORS); print(*c.CONTROLLERS); print(c.DEFAULT_ESTIMATOR, c.DEFAULT_CONTROLLER, c.PAPER_ESTIMATOR, c.PAPER_CONTROLLER)')
[ "${#CONTROLLERS[@]}" -gt 0 ] && [ -n "$PAPER_CONTROLLER" ] || { echo "run_cycle.sh: error: cannot read the accepted names from $ROOT/ibev_msgs_py/ibev_msgs_py/catalogue.py with $CATALOGUE_PY" >&2; exit 2; }
MODES=(processes composed)
TIME_MODES=(sim realtime)

usage() {
  cat <<EOF
Usage: scripts/run_cycle.sh [options] [-- ROS_ARGS...]

Runs one drive cycle through the ibev ROS 2 nodes in lock-step simulated time and leaves
in the run directory: bag/ (rosbag2, mcap), report.json (the fields of ibev-sim --json),
plots/*.png (Fig. 7 panels), params.yaml, linear_model.json and run.log.

Options:
  --model M         design model (default IMK-1), run on the plant the paper tests it on
                    (SMK-1 -> IMK-1, SMK-2 -> IMK-3, IMK-k -> IMK-k, torque twins alike);
                    one of: ${MODELS[*]}
  --cycle C         drive cycle name or CSV path (default flat: the paper's 0 to 60 km/h
                    profile); names: see .venv/bin/ibev-cycles
  --estimator E     default $DEFAULT_ESTIMATOR (predicts with the applied duty of
                    plant/motor, corrects with its motor current; the paper's:
                    $PAPER_ESTIMATOR); one of: ${ESTIMATORS[*]} (none: the controller sees
                    the true plant state)
  --controller L    default $DEFAULT_CONTROLLER (reference feedforward, applied-duty
                    anti-windup; the paper's: $PAPER_CONTROLLER; docs/control_laws.md);
                    one of: ${CONTROLLERS[*]}
  --mode M          one of: ${MODES[*]} (default processes: one process per node;
                    composed: all nodes in one process on one EventsExecutor)
  --rate-hz R       control rate in Hz, 1 to 10000 (default 100)
  --time-mode T     sim (default: lock-step simulated time, as fast as the nodes go) or
                    realtime (the simulated plant on the wall clock at --rate-hz; the run
                    lasts the cycle's duration)
  --plant P         sim (default: the simulated plant) or external: every node but the
                    plant; a vehicle driver on the same ROS_DOMAIN_ID and namespace takes
                    its place (needs --time-mode realtime; the script prints what it must
                    publish and waits IBEV_DRIVER_TIMEOUT_S, default 60 s, for it)
  --noise           measurement noise on the output y (variance R_vv = 0.2)
  --seed N          seed of the noise generator, integer >= 0 (default 0)
  --vehicle V       vehicle of the plant and the design: a name (--list-vehicles; a family
                    such as paper_fit runs its member of the plant's chemistry) or a
                    parameter file (default: molina_itb3); not with --params params_path
  --list-vehicles   list the vehicle names and exit
  --no-plots        leave out plots/ (saves the ibev-analyse pass over the bag; the report
                    is the same; plots can be drawn later: ibev-analyse RUN/bag --plots DIR)
  --out DIR         run directory (default runs/<timestamp>/); created if missing, must be
                    writable and hold no earlier run (report.json or bag/)
  --params FILE     node parameter overrides, YAML in the ros__parameters form, merged over
                    config/run_defaults.yaml, e.g.
                      /**/plant:
                        ros__parameters:
                          u_min: -0.8
                          params_path: my_vehicle.yaml   # vehicle parameter set (read-only)
                    values that the options above fix (rate_hz, model, cycle, ...) are not
                    accepted; every node's parameters are checked before any node starts
  -h, --help        this help
  -- ROS_ARGS...    passed to every node, e.g. -- -r __ns:=/car1

Environment:
  ROS_DOMAIN_ID     used as is when set; otherwise a free id in 200..232 is picked and held
                    with flock on /tmp/ibev-domain-<id>.lock for the run
  ROS_AUTOMATIC_DISCOVERY_RANGE   defaults to LOCALHOST
  IBEV_EXECUTOR     events (default) or single: executor of each node process
  IBEV_RUN_TIMEOUT_S  stop everything and fail after this many seconds (default 3600)
  IBEV_FAULT_GRACE_S  after a node fails, the others get this long to go safe and exit
                    before SIGTERM (default: the plant's watchdog_timeout_s + 3)
  IBEV_STOP_TIMEOUT_S  SIGKILL a node this long after SIGTERM (default 10)

Faults (docs/ros_runtime.md): a failed or killed node makes the run incomplete; report.json
then says complete: false, faults and incomplete_reason (a killed energy monitor: the
others finish and the report comes from its partial bag). Child PIDs: RUN/pids.

Exit status: 0 when every node finished cleanly and the report was written; 1 if a node
failed or the run timed out (report.json marked incomplete); 130 / 143 when stopped by
SIGINT / SIGTERM (every node stopped, report.json: interrupted); 2 for a bad option or
configuration (unknown model or cycle, invalid cycle CSV, malformed YAML, unknown or
out-of-range parameter, --out not writable): then the error names the item and what is
accepted, and no node is started.
EOF
}

die_usage() { echo "run_cycle.sh: error: $*" >&2; echo "Try 'scripts/run_cycle.sh --help'." >&2; exit 2; }
in_list() { local x="$1"; shift; for v in "$@"; do [ "$v" = "$x" ] && return 0; done; return 1; }
need_value() { [ $# -ge 2 ] && [ -n "$2" ] || die_usage "$1 needs a value"; }

MODEL=IMK-1; CYCLE=flat; ESTIMATOR=$DEFAULT_ESTIMATOR; CONTROLLER=$DEFAULT_CONTROLLER; MODE=processes; TIME_MODE=sim; RATE_HZ=100; NOISE=0; SEED=0; OUT=""
PARAMS=""; VEHICLE_ARG=""; LIST_VEHICLES=0; PLANT_SRC=sim; PLOTS=1
ROS_EXTRA=()
while [ $# -gt 0 ]; do
  case "$1" in
    -h|--help) usage; exit 0 ;;
    --model) need_value "$@"; MODEL="$2"; shift 2
      in_list "$MODEL" "${MODELS[@]}" || die_usage "--model '$MODEL' is not accepted; accepted: ${MODELS[*]}" ;;
    --cycle) need_value "$@"; CYCLE="$2"; shift 2 ;;
    --estimator) need_value "$@"; ESTIMATOR="$2"; shift 2
      in_list "$ESTIMATOR" "${ESTIMATORS[@]}" || die_usage "--estimator '$ESTIMATOR' is not accepted; accepted: ${ESTIMATORS[*]}" ;;
    --controller) need_value "$@"; CONTROLLER="$2"; shift 2
      in_list "$CONTROLLER" "${CONTROLLERS[@]}" || die_usage "--controller '$CONTROLLER' is not accepted; accepted: ${CONTROLLERS[*]}" ;;
    --time-mode) need_value "$@"; TIME_MODE="$2"; shift 2
      in_list "$TIME_MODE" "${TIME_MODES[@]}" || die_usage "--time-mode '$TIME_MODE' is not accepted; accepted: ${TIME_MODES[*]}" ;;
    --mode) need_value "$@"; MODE="$2"; shift 2
      in_list "$MODE" "${MODES[@]}" || die_usage "--mode '$MODE' is not accepted; accepted: ${MODES[*]}" ;;
    --rate-hz) need_value "$@"; RATE_HZ="$2"; shift 2
      [[ "$RATE_HZ" =~ ^[0-9]+([.][0-9]+)?$ ]] && awk -v r="$RATE_HZ" 'BEGIN{exit !(r>=1 && r<=10000)}' \
        || die_usage "--rate-hz '$RATE_HZ' is not accepted; accepted: a number from 1 to 10000" ;;
    --plant) need_value "$@"; PLANT_SRC="$2"; shift 2
      in_list "$PLANT_SRC" sim external || die_usage "--plant '$PLANT_SRC' is not accepted; accepted: sim external" ;;
    --noise) NOISE=1; shift ;;
    --no-plots) PLOTS=0; shift ;;
    --seed) need_value "$@"; SEED="$2"; shift 2
      [[ "$SEED" =~ ^[0-9]+$ ]] || die_usage "--seed '$SEED' is not accepted; accepted: an integer >= 0" ;;
    --out) need_value "$@"; OUT="$2"; shift 2 ;;
    --params) need_value "$@"; PARAMS="$2"; shift 2
      [ -f "$PARAMS" ] && [ -r "$PARAMS" ] \
        || die_usage "--params '$PARAMS' is not accepted; accepted: a readable YAML file" ;;
    --vehicle) need_value "$@"; VEHICLE_ARG="$2"; shift 2 ;;
    --list-vehicles) LIST_VEHICLES=1; shift ;;
    --) shift; ROS_EXTRA=("$@"); break ;;
    *) die_usage "unknown option '$1'; accepted: --model --cycle --estimator --controller --mode --time-mode --rate-hz --plant --noise --no-plots --seed --out --params --vehicle --list-vehicles --help, then -- ROS_ARGS" ;;
  esac
done

[ "$PLANT_SRC" = external ] && [ "$TIME_MODE" != realtime ] \
  && die_usage "--plant external needs --time-mode realtime (a vehicle driver runs on the wall clock; sim mode's lock-step is the simulated plant's)"
DRIVER_TIMEOUT_S="${IBEV_DRIVER_TIMEOUT_S:-60}"
if [ "$PLANT_SRC" = external ]; then
  [[ "$DRIVER_TIMEOUT_S" =~ ^[0-9]+([.][0-9]+)?$ ]] && awk -v t="$DRIVER_TIMEOUT_S" 'BEGIN{exit !(t>0)}' \
    || die_usage "IBEV_DRIVER_TIMEOUT_S '$DRIVER_TIMEOUT_S' is not accepted; accepted: a number of seconds > 0"
fi

bash "$ROOT/scripts/setup.sh"
BIN="$ROOT/.venv/bin"
[ "$LIST_VEHICLES" = 1 ] && exec "$BIN/ibev-sim" --list-vehicles
VEHICLE_FILE=""
if [ -n "$VEHICLE_ARG" ]; then
  # a name or file resolved to the plant's parameter file; the error lists the names
  VEHICLE_FILE="$("$BIN/python" - "$VEHICLE_ARG" "$MODEL" <<'PY'
import sys
from ibev_msgs_py.catalogue import plant_of
from ibev_plant.params import vehicle_path
try:
    print(vehicle_path(sys.argv[1], plant_of(sys.argv[2])).resolve())
except ValueError as exc:
    sys.exit(f"run_cycle.sh: error: --vehicle {exc}")
PY
)" || die_usage "--vehicle '$VEHICLE_ARG' is not accepted; see --list-vehicles"
fi

[ -n "$OUT" ] || OUT="$ROOT/runs/$(date -u +%Y%m%dT%H%M%SZ)-$$"
bad_out() { echo "run_cycle.sh: error: --out '$OUT' $*; accepted: a writable directory that holds no earlier run" >&2; exit 2; }
if [ -e "$OUT" ] && [ ! -d "$OUT" ]; then bad_out "exists and is not a directory"; fi
if [ -e "$OUT/report.json" ] || [ -e "$OUT/bag" ]; then
  bad_out "already holds a run (report.json or bag/)"
fi
mkdir_err="$(mkdir -p -- "$OUT" 2>&1)" || bad_out "cannot be created (${mkdir_err#mkdir: })"
probe="$OUT/.ibev-write-test-$$"
{ : > "$probe"; } 2>/dev/null && rm -f -- "$probe" || bad_out "is not writable"
OUT="$(cd "$OUT" && pwd)"
LOG="$OUT/run.log"
: > "$LOG"
say() { echo "[run_cycle] $*" | tee -a "$LOG" >&2; }

export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export MPLBACKEND="${MPLBACKEND:-Agg}"
export PYTHONUNBUFFERED=1
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  # hold a lock on a free domain id for the whole run (fd 9 stays open until exit)
  for id in $(seq 200 232 | shuf); do
    exec 9>"/tmp/ibev-domain-$id.lock"
    if flock -n 9; then export ROS_DOMAIN_ID="$id"; break; fi
    exec 9>&-
  done
  [ -n "${ROS_DOMAIN_ID:-}" ] || { say "error: no free ROS_DOMAIN_ID in 200..232 (all locked)"; exit 1; }
fi

say "model=$MODEL cycle=$CYCLE estimator=$ESTIMATOR controller=$CONTROLLER mode=$MODE time_mode=$TIME_MODE rate_hz=$RATE_HZ noise=$NOISE seed=$SEED"
say "run directory $OUT, ROS_DOMAIN_ID=$ROS_DOMAIN_ID, discovery $ROS_AUTOMATIC_DISCOVERY_RANGE"

# `composed plan` validates everything, then writes the node parameters and the design
# model's linearization (on the run's vehicle: the plant's params_path, else the default set),
# which estimator and controller read
rm -f -- "$OUT/linear_model.json"
plan_args=(--model "$MODEL" --cycle "$CYCLE" --estimator "$ESTIMATOR" --controller "$CONTROLLER"
           --rate-hz "$RATE_HZ" --time-mode "$TIME_MODE"
           --seed "$SEED" --linear-model "$OUT/linear_model.json"
           --defaults "$ROOT/config/run_defaults.yaml" --plant "$PLANT_SRC" --out "$OUT")
[ "$NOISE" = 1 ] && plan_args+=(--noise)
if [ -n "$VEHICLE_FILE" ]; then
  # the vehicle as the plant's params_path, merged into the user's --params
  vehicle_params="$OUT/.vehicle-params.yaml"
  "$BIN/python" - "$PARAMS" "$VEHICLE_FILE" "$vehicle_params" <<'PY' || exit 2
import sys, yaml
src, vehicle, dst = sys.argv[1:]
try:
    doc = (yaml.safe_load(open(src)) if src else None) or {}
except yaml.YAMLError:
    doc = None  # the planner names the malformed --params file and its line
if isinstance(doc, dict):
    keys = [k for k in doc if str(k) in ("plant", "/**/plant")]
    if any("params_path" in ((doc[k] or {}).get("ros__parameters") or {}) for k in keys
           if isinstance(doc[k], dict)):
        sys.exit("run_cycle.sh: error: --vehicle and --params plant.params_path both give the "
                 "vehicle; accepted: one of them")
    key = "/**/plant" if "/**/plant" not in doc else ("plant" if "plant" not in doc else None)
    if key is None:
        doc["/**/plant"].setdefault("ros__parameters", {})["params_path"] = vehicle
    else:
        doc[key] = {"ros__parameters": {"params_path": vehicle}}
    yaml.safe_dump(doc, open(dst, "w"), sort_keys=False)
else:
    open(dst, "w").write(open(src).read() if src else "")
PY
  PARAMS="$vehicle_params"
fi
[ -n "$PARAMS" ] && plan_args+=(--params "$PARAMS")
# validates the cycle and every node's parameters; on an error no node is started
plan_err="$OUT/.plan-stderr"   # inside the run directory, removed below
if ! PLAN="$("$BIN/composed" plan "${plan_args[@]}" 2>"$plan_err")"; then
  cat "$plan_err" >> "$LOG"; cat "$plan_err" >&2; rm -f -- "$plan_err" "$OUT/.vehicle-params.yaml"
  say "error: bad configuration; no node was started"
  exit 2
fi
cat "$plan_err" >> "$LOG"; rm -f -- "$plan_err"
[ -n "$VEHICLE_FILE" ] && rm -f -- "$OUT/.vehicle-params.yaml"
eval "$PLAN"   # NODES (without the plant when external), N_STEPS, VEHICLE, DESIGN_MODEL, ...
[ -n "$VEHICLE" ] && say "vehicle parameters $VEHICLE (plant and design model)"
say "design $DESIGN_MODEL on plant $PLANT_MODEL: $N_STEPS steps ($DURATION_S s simulated); nodes $NODES"

ROS_ARGS=(--ros-args --params-file "$OUT/params.yaml" "${ROS_EXTRA[@]}")
if [ "$PLANT_SRC" = external ]; then
  say "plant: external. A vehicle driver on ROS_DOMAIN_ID=$ROS_DOMAIN_ID (namespace of the ROS args) takes its place; within $DRIVER_TIMEOUT_S s (IBEV_DRIVER_TIMEOUT_S) it"
  say "  publishes plant/start once, latched (std_msgs/Header, stamp t_0 = its step 0), before its first sample;"
  say "  then at $RATE_HZ Hz, stamped t_0 + k/$RATE_HZ s: plant/joint_states, plant/battery (ROS sign: current < 0 discharging), plant/motor (x i_m A, y applied V_m V, z V_b V), plant/vehicle_speed;"
  say "  subscribes control/command (x = duty in [-1, 1]; apply the latest valid one) and reference/end (latched: stop after that step);"
  say "  QoS reliable, depth 100 (plant/start: transient local, depth 1). The whole table: README.md, 'Topic contract'."
fi

# ------------------------------------------------------------------ process supervision
# Fault policy (docs/ros_runtime.md, "Faults and interrupts"):
# * a child exiting 0 has finished its part of the cycle;
# * the energy monitor exits non-zero or is killed: the other nodes finish the cycle
#   undisturbed, then ibev-analyse writes report.json from the partial bag (complete: false,
#   `fault` names the monitor's exit);
# * any other child exits non-zero or is killed (the plant's watchdog exit 3 included): the
#   survivors get IBEV_FAULT_GRACE_S (default: the plant's watchdog_timeout_s + 3 s) to go
#   safe and exit; the grace ends early once the plant, the time master, is gone (nothing
#   can advance without it; the monitor, which then ends by itself once it has taken what
#   the plant flushed, gets up to IBEV_STOP_TIMEOUT_S for that); then every remaining child
#   gets SIGTERM (a monitor still running writes report.json: complete false, last_step),
#   SIGKILL after IBEV_STOP_TIMEOUT_S (10 s);
# * SIGINT/SIGTERM to this script: SIGTERM to every child, the same bounded wait, then
#   report.json says complete: false, interrupted: true, last_step, steps_planned and
#   progress_frac; exit 130 (INT) or 143 (TERM).
# Every fault case exits 1 and report.json carries `faults` and `incomplete_reason`.
# Child PIDs: "started <node> pid N" in run.log and "<node> <pid>" lines in RUN/pids.
is_number() { [[ "$1" =~ ^[0-9]+([.][0-9]+)?$ ]]; }
WATCHDOG_S="$(awk '$1 == "watchdog_timeout_s:" {print $2; exit}' "$OUT/params.yaml")"
is_number "${WATCHDOG_S:-}" || WATCHDOG_S=2.0   # the plant's default (PlantNodeParams)
GRACE_S="${IBEV_FAULT_GRACE_S:-$(awk -v w="$WATCHDOG_S" 'BEGIN{print w + 3}')}"
is_number "$GRACE_S" || { say "error: IBEV_FAULT_GRACE_S '$GRACE_S' is not accepted; accepted: a number of seconds >= 0"; exit 2; }
STOP_TIMEOUT_S="${IBEV_STOP_TIMEOUT_S:-10}"
is_number "$STOP_TIMEOUT_S" || { say "error: IBEV_STOP_TIMEOUT_S '$STOP_TIMEOUT_S' is not accepted; accepted: a number of seconds >= 0"; exit 2; }
TIMEOUT_S="${IBEV_RUN_TIMEOUT_S:-3600}"

PIDS=(); NAMES=(); RCS=()   # RCS[i]: exit status once reaped, "" while running
FAULTS=()                   # "node:pid:status" of children that failed on their own
STOPPING=0                  # 1 once this script sends SIGTERM: exits then are not faults
PIDFILE="$OUT/pids"
: > "$PIDFILE"
start() {  # name, command...
  local name="$1"; shift
  "$@" >>"$LOG" 2>&1 &
  PIDS+=("$!"); NAMES+=("$name"); RCS+=("")
  echo "$name $!" >> "$PIDFILE"
  say "started $name pid $!"
}
running() {  # PIDs not reaped yet
  local i out=()
  for i in "${!PIDS[@]}"; do [ -n "${RCS[$i]}" ] || out+=("${PIDS[$i]}"); done
  echo "${out[*]}"
}
running_named() {  # name: 0 if a child of that name is still running
  local i
  for i in "${!PIDS[@]}"; do [ "${NAMES[$i]}" = "$1" ] && [ -z "${RCS[$i]}" ] && return 0; done
  return 1
}
describe_exit() {  # name, status -> text
  local name="$1" rc="$2"
  if [ "$rc" -gt 128 ] && [ "$rc" -lt 160 ]; then
    echo "was killed by signal $((rc - 128)) (SIG$(kill -l $((rc - 128)) 2>/dev/null || echo '?'))"
  elif [ "$name" = plant ] && [ "$rc" = 3 ]; then
    echo "exited with status 3 (watchdog: safe command applied, run incomplete)"
  elif [ "$name" = driver_wait ] && [ "$rc" = 1 ]; then
    echo "found no vehicle driver within $DRIVER_TIMEOUT_S s (IBEV_DRIVER_TIMEOUT_S; which topics lack a publisher: run.log)"
  else
    echo "exited with status $rc"
  fi
}
reap() {  # index, status: record a child's end
  local i="$1" rc="$2" name="${NAMES[$1]}" pid="${PIDS[$1]}"
  RCS[$i]="$rc"
  if [ "$rc" = 0 ]; then
    say "$name finished"
  elif [ "$STOPPING" = 1 ] && ! { [ "$name" = plant ] && [ "$rc" = 3 ]; }; then
    say "$name (pid $pid) $(describe_exit "$name" "$rc") after being stopped"
  else
    FAULTS+=("$name:$pid:$rc")
    if [ "$name" = energy_monitor ]; then
      say "error: energy_monitor (pid $pid) $(describe_exit "$name" "$rc"); the other nodes finish the cycle, report.json will come from the partial bag"
    elif [ -z "$(running)" ]; then
      say "error: $name (pid $pid) $(describe_exit "$name" "$rc")"
    elif [ -z "$GRACE_TIMER" ] && [ "$STOPPING" = 0 ]; then
      say "error: $name (pid $pid) $(describe_exit "$name" "$rc"); giving the other nodes $GRACE_S s (IBEV_FAULT_GRACE_S) to go safe and exit"
      # a child the main loop waits for, not a signal: see the timeout's comment below
      ( exec sleep "$GRACE_S" ) >/dev/null 2>&1 </dev/null &
      GRACE_TIMER=$!
    else
      say "error: $name (pid $pid) $(describe_exit "$name" "$rc")"
    fi
  fi
}
stop_all() {  # SIGTERM every running child, bounded wait, then SIGKILL; reap them all
  local i rc n
  STOPPING=1
  for i in "${!PIDS[@]}"; do
    [ -n "${RCS[$i]}" ] || kill -TERM "${PIDS[$i]}" 2>/dev/null || true
  done
  n=$(awk -v s="$STOP_TIMEOUT_S" 'BEGIN{print int(s * 10 + 0.5)}')
  for _ in $(seq "$n"); do
    local alive=0
    for i in "${!PIDS[@]}"; do
      [ -z "${RCS[$i]}" ] && kill -0 "${PIDS[$i]}" 2>/dev/null && alive=1
    done
    [ "$alive" = 0 ] && break
    sleep 0.1
  done
  for i in "${!PIDS[@]}"; do
    if [ -z "${RCS[$i]}" ] && kill -0 "${PIDS[$i]}" 2>/dev/null; then
      say "warning: ${NAMES[$i]} (pid ${PIDS[$i]}) still running $STOP_TIMEOUT_S s after SIGTERM: SIGKILL"
      kill -KILL "${PIDS[$i]}" 2>/dev/null || true
    fi
  done
  for i in "${!PIDS[@]}"; do
    if [ -z "${RCS[$i]}" ]; then
      set +e; wait "${PIDS[$i]}"; rc=$?; set -e
      reap "$i" "$rc"
    fi
  done
}
settle_monitor() {  # the monitor ends by itself once the plant's writers are gone, after
  # taking what the plant flushed last (a SIGTERM now would drop it): wait for that, bounded
  local i rc n
  n=$(awk -v s="$STOP_TIMEOUT_S" 'BEGIN{print int(s * 10 + 0.5)}')
  for i in "${!PIDS[@]}"; do
    [ "${NAMES[$i]}" = energy_monitor ] && [ -z "${RCS[$i]}" ] || continue
    for _ in $(seq "$n"); do
      kill -0 "${PIDS[$i]}" 2>/dev/null || break
      [ "$(awk '{print $3}' "/proc/${PIDS[$i]}/stat" 2>/dev/null)" = Z ] && break
      sleep 0.1
    done
    if ! kill -0 "${PIDS[$i]}" 2>/dev/null || [ "$(awk '{print $3}' "/proc/${PIDS[$i]}/stat" 2>/dev/null)" = Z ]; then
      set +e; wait "${PIDS[$i]}"; rc=$?; set -e
      reap "$i" "$rc"
    fi
  done
}
PROGRESS_S="${IBEV_PROGRESS_S:-5}"
is_number "$PROGRESS_S" || { say "error: IBEV_PROGRESS_S '$PROGRESS_S' is not accepted; accepted: a number of seconds > 0"; exit 2; }
json_number() {  # key, one-line JSON -> the number (empty for null or absent)
  sed -n "s/.*\"$1\": *\(-\{0,1\}[0-9][0-9.eE+-]*\).*/\1/p" <<< "$2"
}
report_progress() {  # every PROGRESS_S: simulated time, fraction, steps/s, ETA (progress.json)
  local line step sim prev_step=-1 prev_t now t0
  t0=$(date +%s.%N); prev_t=$t0
  trap 'exit 0' TERM   # stopped by the script: quietly (no "Terminated")
  while :; do
    # in the background, so TERM ends the wait at once; holding none of the caller's pipes
    sleep "$PROGRESS_S" </dev/null >/dev/null 2>&1 & wait $!
    line="$(cat "$OUT/progress.json" 2>/dev/null)" || continue
    step="$(json_number last_step "$line")"; sim="$(json_number sim_s "$line")"
    [ -n "$step" ] && [ -n "$sim" ] || continue
    now=$(date +%s.%N)
    say "$(awk -v k="$step" -v k0="$prev_step" -v t="$now" -v t0="$prev_t" -v ts="$t0" \
          -v sim="$sim" -v tot="$DURATION_S" -v n="$N_STEPS" 'BEGIN {
      rate = (t > t0) ? (k - k0) / (t - t0) : 0
      frac = (n > 0) ? (k + 1) / n : 0
      line = sprintf("progress: %.1f s of %.1f s simulated (%.0f %%), %.0f steps/s", sim, tot, 100 * frac, rate)
      if (rate > 0 && k + 1 < n) {
        eta = (n - k - 1) / rate
        if (eta < 100) line = line sprintf(", ETA %.0f s", eta)
        else line = line sprintf(", ETA %d min %02d s", int(eta / 60), int(eta) % 60)
      }
      line = line sprintf(", %.0f s elapsed", t - ts)
      print line }')"
    prev_step=$step; prev_t=$now
  done
}
stop_timer() {  # pid of a "( sleep; kill )" timer subshell
  [ -n "$1" ] || return 0
  pkill -TERM -P "$1" 2>/dev/null || true   # its sleep, by parent pid
  kill "$1" 2>/dev/null || true
  wait "$1" 2>/dev/null || true
}
INTERRUPTED=""; TIMED_OUT=0; GRACE_OVER=0; WATCHDOG=""; GRACE_TIMER=""; REPORTER=""
trap 'INTERRUPTED=INT' INT
trap 'INTERRUPTED=TERM' TERM
# safety net: whatever ends this script, no child outlives it
trap 'for p in $(running); do kill -KILL "$p" 2>/dev/null || true; done; stop_timer "$WATCHDOG"; stop_timer "$GRACE_TIMER"; stop_timer "$REPORTER"' EXIT

T0=$(date +%s.%N)
if [ "$MODE" = composed ]; then
  start composed "$BIN/composed" --nodes "$NODES" "${ROS_ARGS[@]}"
else
  IFS=, read -r -a node_list <<< "$NODES"
  for n in "${node_list[@]}"; do start "$n" "$BIN/$n" "${ROS_ARGS[@]}"; done
fi
if [ "$PLANT_SRC" = external ]; then
  start driver_wait "$BIN/python" -m ibev_energy.monitor.driver_wait --timeout-s "$DRIVER_TIMEOUT_S" "${ROS_ARGS[@]}"
fi

# The run's timeout and the fault grace period are sleeping children that the main loop's
# `wait -n` waits for with the nodes: when one ends, its time is up. Not a signal to this
# script: bash 5.2 aborts a script (exit 2, "trap: line 2: unexpected EOF while looking for
# matching `)'") when a trap runs while it parses a $(...), which this script does all the
# time (docs/testing.md). The timers' output goes to /dev/null: a lingering sleep must not
# hold the caller's pipes.
( exec sleep "$TIMEOUT_S" ) >/dev/null 2>&1 </dev/null &
WATCHDOG=$!
# progress lines go to stderr and run.log (the caller's stdout gets only the run directory)
( trap - INT TERM USR1 USR2 EXIT; report_progress ) </dev/null &
REPORTER=$!
while :; do
  read -r -a alive <<< "$(running)"
  [ "${#alive[@]}" -gt 0 ] || break
  [ -z "$INTERRUPTED" ] && [ "$TIMED_OUT" = 0 ] && [ "$GRACE_OVER" = 0 ] || break
  if [ -n "$GRACE_TIMER" ] && { [ "$PLANT_SRC" = external ] || ! running_named plant; }; then
    if [ "$PLANT_SRC" = external ]; then
      say "a fault with an external plant: this script cannot make the driver go safe; stopping the nodes"
    else
      say "the plant (time master) is gone: nothing can advance; stopping the other nodes"
    fi
    settle_monitor
    break
  fi
  done_pid=""
  set +e
  # returns early (done_pid unset) on a signal; the timers are waited for with the nodes
  wait -n -p done_pid "${alive[@]}" "$WATCHDOG" ${GRACE_TIMER:+"$GRACE_TIMER"}; rc=$?
  set -e
  [ -n "${done_pid:-}" ] || continue
  [ "$done_pid" = "$WATCHDOG" ] && TIMED_OUT=1
  [ "$done_pid" = "$GRACE_TIMER" ] && GRACE_OVER=1
  for i in "${!PIDS[@]}"; do [ "${PIDS[$i]}" = "$done_pid" ] && reap "$i" "$rc"; done
done
[ -n "$INTERRUPTED" ] && say "interrupted by SIG$INTERRUPTED: stopping the nodes"
[ "$TIMED_OUT" = 1 ] && say "error: timeout after $TIMEOUT_S s (IBEV_RUN_TIMEOUT_S); stopping the nodes"
[ "$GRACE_OVER" = 1 ] && say "grace period of $GRACE_S s over: stopping the remaining nodes"
stop_timer "$REPORTER"; REPORTER=""
stop_all
stop_timer "$WATCHDOG"; stop_timer "$GRACE_TIMER"
STOP_SIGNAL="$INTERRUPTED"   # a signal from here on is ignored: the report gets finished
T1=$(date +%s.%N)
WALL_S=$(awk -v a="$T0" -v b="$T1" 'BEGIN{printf "%.3f", b-a}')

# ------------------------------------------------------------------ report
REPORT="$OUT/report.json"
INCOMPLETE=0
{ [ "${#FAULTS[@]}" -gt 0 ] || [ -n "$STOP_SIGNAL" ] || [ "$TIMED_OUT" = 1 ]; } && INCOMPLETE=1
if [ "$INCOMPLETE" = 0 ]; then
  say "nodes done in $WALL_S s"
else
  say "run incomplete after $WALL_S s; see $LOG"
fi
PLOTS_DONE=0
if [ -d "$OUT/bag" ] && [ ! -f "$OUT/bag/metadata.yaml" ]; then
  # the recorder was killed: copy what it flushed into a closed bag every rosbag2 tool opens
  say "the bag was not closed (recorder killed): recovering it (original kept as bag.partial/)"
  "$BIN/python" -c 'import sys; from ibev_energy.monitor.bag import recover_main; sys.exit(recover_main(sys.argv[1:]))' \
    "$OUT/bag" 2>&1 | tee -a "$LOG" >&2 || say "warning: bag recovery failed; the unclosed bag stays as it is"
fi
if [ ! -f "$REPORT" ] && [ -d "$OUT/bag" ]; then
  say "no report.json from the energy monitor: writing it from the bag (ibev-analyse $OUT/bag --json)"
  plot_args=(); [ "$PLOTS" = 1 ] && plot_args=(--plots "$OUT/plots")
  if "$BIN/ibev-analyse" "$OUT/bag" --json ${plot_args[@]+"${plot_args[@]}"} > "$REPORT.tmp" 2>>"$LOG"; then
    mv -f "$REPORT.tmp" "$REPORT"; PLOTS_DONE=$PLOTS
  else
    rm -f "$REPORT.tmp"; say "error: ibev-analyse could not read $OUT/bag (see $LOG)"
  fi
  INCOMPLETE=1
fi
if [ "$INCOMPLETE" = 1 ]; then
  mark_args=("$OUT" --steps-planned "$N_STEPS")
  for f in "${FAULTS[@]}"; do mark_args+=(--fault "$f"); done
  [ -n "$STOP_SIGNAL" ] && mark_args+=(--interrupted "SIG$STOP_SIGNAL")
  [ "$TIMED_OUT" = 1 ] && mark_args+=(--timed-out "$TIMEOUT_S")
  # shellcheck disable=SC2016
  if ! "$BIN/python" -c 'import sys; from ibev_energy.monitor.analyse import mark_main; sys.exit(mark_main(sys.argv[1:]))' \
      "${mark_args[@]}" 2>&1 | tee -a "$LOG" >&2; then
    say "error: could not mark $REPORT incomplete"
  fi
elif [ ! -f "$REPORT" ]; then
  say "error: the energy monitor wrote no $REPORT"; exit 1
fi
if [ "$PLOTS" = 1 ] && [ "$PLOTS_DONE" = 0 ] && [ -d "$OUT/bag" ]; then
  if ! "$BIN/ibev-analyse" "$OUT/bag" --plots "$OUT/plots" >>"$LOG" 2>&1; then
    say "error: ibev-analyse $OUT/bag --plots $OUT/plots failed (see $LOG)"
    [ "$INCOMPLETE" = 1 ] || exit 1
  fi
fi
if [ -f "$REPORT" ]; then  # the summary a person reads (incomplete runs too)
  "$BIN/python" -m ibev_energy.monitor.summary "$REPORT" 2>>"$LOG" | while IFS= read -r l; do say "$l"; done || true
fi
if [ -n "$STOP_SIGNAL" ]; then
  say "stopped by SIG$STOP_SIGNAL: $OUT (report.json: complete false, interrupted)"
  [ "$STOP_SIGNAL" = INT ] && exit 130
  exit 143
fi
if [ "$INCOMPLETE" = 1 ]; then
  say "run FAILED: $OUT (report.json: complete false, faults, incomplete_reason)"
  exit 1
fi
if [ "$PLOTS" = 1 ]; then say "done: $OUT (report.json, bag/, plots/, run.log)"
else say "done: $OUT (report.json, bag/, run.log; no plots: --no-plots)"; fi
echo "$OUT"
