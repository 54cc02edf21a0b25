#!/usr/bin/env bash
# run_all.sh: the paper's experiment grids as one job list, run here (--jobs N) or as a SLURM array,
# then the paper's tables and figures (results.py).
#
#   bash run_all.sh --quick                                   # smoke scale, ~10 min on 2 cores
#   bash run_all.sh --suite offline --algo iql --envs mujoco --seeds 10      # Table 2, MuJoCo rows
#   bash run_all.sh --suite offline --algo rebrac-tuned --envs local --dry-run   # print the jobs
#   bash run_all.sh --suite experts --envs mujoco --launcher slurm --partition gpu --time 12:00:00
#   bash run_all.sh --suite cpu-repro --jobs 2       # the reduced-budget reproduction (README)
#
# Runs whose summary.json is finished are skipped, unfinished ones resume (--resume), a failed run
# is reported at the end with its log's last line and does not stop the others; Ctrl-C stops the
# runs this script started. Logs: <out>/logs/. See README "Reproducing the paper".
set -uo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)

SUITE=offline ALGOS="" ENVS="" REWARDS="" SEEDS="" STEPS="" EXPERTS="1,5,10,20" OUT=results METRIC=""
OUT_SET="" JOBS=1 DRY=0 LAUNCHER=local QUICK=0 STACK=0 COMPILE=0 EVAL_EVERY="" EVAL_EPISODES=""
PYTHON=${PYTHON:-python} PARTITION="" TIME="" CPUS=1 MEM="" GRES=""

usage() {
  sed -n '2,12p' "$0" | sed 's/^# \{0,1\}//'
  cat <<'EOF'
Flags: --suite {offline,online,experts,all,cpu-repro} --algo {iql,rebrac,rebrac-tuned,td3bc,drqv2}[,...]
  --envs LIST (ids or mujoco, adroit, antmaze, metaworld, local) --rewards LIST --seeds N
  --steps N --experts 1,5,10,20 --metric {cosine,euclidean} --out DIR --jobs N --dry-run
  --launcher {local,slurm} --stack-seeds (IQL: all seeds of a cell in one process, iql.py --seeds)
  --compile (IQL: torch.compile the losses, ~10% faster after ~1 min; needs a C++ compiler)
  --partition P --time T --cpus-per-task C --mem M --gres G (SLURM) --eval-every N
  --eval-episodes N --quick
EOF
}
die() { echo "run_all.sh: error: $*" >&2; exit 2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --suite|--algo|--envs|--rewards|--seeds|--steps|--experts|--metric|--out|--jobs|--launcher|--partition|\
    --time|--cpus-per-task|--mem|--gres|--eval-every|--eval-episodes)
      [ $# -ge 2 ] || die "$1 needs a value" ;;
  esac
  case "$1" in
    --suite) SUITE=$2; shift ;;
    --algo) ALGOS=$2; shift ;;
    --envs) ENVS=$2; shift ;;
    --rewards) REWARDS=$2; shift ;;
    --seeds) SEEDS=$2; shift ;;
    --steps) STEPS=$2; shift ;;
    --experts) EXPERTS=$2; shift ;;
    --metric) METRIC=$2; shift ;;
    --out) OUT=$2 OUT_SET=1; shift ;;
    --jobs) JOBS=$2; shift ;;
    --dry-run) DRY=1 ;;
    --stack-seeds) STACK=1 ;;
    --compile) COMPILE=1 ;;
    --launcher) LAUNCHER=$2; shift ;;
    --partition) PARTITION=$2; shift ;;
    --time) TIME=$2; shift ;;
    --cpus-per-task) CPUS=$2; shift ;;
    --mem) MEM=$2; shift ;;
    --gres) GRES=$2; shift ;;
    --eval-every) EVAL_EVERY=$2; shift ;;
    --eval-episodes) EVAL_EPISODES=$2; shift ;;
    --quick) QUICK=1 ;;
    -h|--help) usage; exit 0 ;;
    *) die "unknown flag $1 (see --help)" ;;
  esac
  shift
done

# ----- the paper's grids -----
MUJOCO=$(for e in hopper halfcheetah walker2d; do for d in medium-replay medium medium-expert; do
  printf '%s,' "$e-$d-v2"; done; done)
ADROIT=$(for e in pen door hammer relocate; do for d in human cloned; do printf '%s,' "$e-$d-v1"; done; done)
ANTMAZE=$(for m in umaze umaze-diverse medium-play medium-diverse large-play large-diverse; do
  printf '%s,' "antmaze-$m-v2"; done)
METAWORLD="window-open-v3,door-open-v3,door-lock-v3,push-v3,stick-push-v3,basketball-v3,"
METAWORLD+="button-press-topdown-v3,hand-insert-v3,lever-pull-v3,"
LOCAL="hopper-medium-replay-local,hopper-medium-local,hopper-medium-expert-local,"

expand_envs() {  # domain names -> dataset ids, comma-separated
  local out="" e
  for e in ${1//,/ }; do
    case "$e" in
      mujoco) out+=$MUJOCO ;; adroit) out+=$ADROIT ;; antmaze) out+=$ANTMAZE ;;
      metaworld) out+=$METAWORLD ;; local) out+=$LOCAL ;; *) out+="$e," ;;
    esac
  done
  echo "${out%,}"
}

check_int() { [[ "$2" =~ ^[1-9][0-9]*$ ]] || die "$1 must be an integer >= 1, got '$2'"; }
case "$SUITE" in
  offline|online|experts|all|cpu-repro) ;;
  *) die "--suite must be offline, online, experts, all or cpu-repro" ;;
esac
case "$LAUNCHER" in local|slurm) ;; *) die "--launcher must be local or slurm" ;; esac
case "$METRIC" in ""|cosine|euclidean) ;; *) die "--metric must be cosine or euclidean" ;; esac
check_int --jobs "$JOBS"
for flag in SEEDS STEPS EVAL_EVERY EVAL_EPISODES; do
  name=${flag,,}
  [ -z "${!flag}" ] || check_int "--${name//_/-}" "${!flag}"
done

if [ "$QUICK" = 1 ]; then  # smoke scale: the local hopper set, every reward, a short budget
  if [ -z "${VIRTUAL_ENV:-}" ] && [ "$DRY" = 0 ]; then . ./setup_env.sh || die "set-up failed"; fi
  SUITE=offline ALGOS=${ALGOS:-iql} ENVS=${ENVS:-hopper-medium-replay-local} SEEDS=${SEEDS:-1}
  QUICK_ONLINE_STEPS=${STEPS:-15000}
  STEPS=${STEPS:-5000} EVAL_EVERY=${EVAL_EVERY:-2500} EVAL_EPISODES=${EVAL_EPISODES:-5}
  [ "$JOBS" = 1 ] && JOBS=2
fi

if [ "$SUITE" = cpu-repro ]; then  # the reduced-budget reproduction on this project's own data
  # IQL: 3 seeds stacked in one process per cell, --compile, 100k updates, eval 10k x 10 episodes.
  [ -n "$OUT_SET" ] || OUT=results/cpu-repro
  ALGOS=${ALGOS:-iql} SEEDS=${SEEDS:-3} STEPS=${STEPS:-100000} STACK=1 COMPILE=1
  EVAL_EVERY=${EVAL_EVERY:-10000} EVAL_EPISODES=${EVAL_EPISODES:-10}
fi

# ----- the job list: one command per line -----
finished() {  # run folder -> true if its summary.json says it ran all its steps
  [ -f "$1/summary.json" ] && "$PYTHON" -c 'import json, sys; s = json.load(open(sys.argv[1]))
sys.exit(0 if s["steps"] >= s["total_steps"] else 1)' "$1/summary.json" 2> /dev/null
}

out_dir() {  # experts -> the --out of a run: Table 4's and K > 1 runs beside, not over, the rest
  local out=$OUT
  [ -z "$METRIC" ] || out="$OUT/$METRIC"
  [ "$1" = 1 ] || out="$out/K$1"
  echo "$out"
}

job() {  # algo env reward seed experts -> the command line, or nothing if the run is finished
  local dir
  dir="$(out_dir "$5")/${2}__${1}__${3}__${4}"
  if finished "$dir"; then echo "skip (finished): $dir" >&2; return; fi
  job_line "$@"
}

job_line() {  # algo env reward seed experts -> the command line (resumed if a checkpoint exists)
  local algo=$1 env=$2 reward=$3 seed=$4 k=$5 out script flags=""
  out=$(out_dir "$k")
  case "$algo" in
    iql) script=iql.py ;;
    rebrac) script=rebrac.py ;;
    rebrac-tuned) script=rebrac.py flags=" --preset tuned" ;;
    td3bc) script=rebrac.py flags=" --td3bc" ;;
    drqv2) script=drqv2.py ;;
    *) die "unknown algo $algo" ;;
  esac
  local dir="$out/${env}__${algo}__${reward}__${seed}"
  local target="--env $env"
  [ "$algo" = drqv2 ] && target="--task $env"
  local cmd="$PYTHON $script $target --reward $reward --seed $seed --out $out --threads 1$flags"
  [ "$k" = 1 ] || cmd+=" --n-experts $k"
  [ -z "$METRIC" ] || cmd+=" --metric $METRIC"
  [ -z "$STEPS" ] || cmd+=" --steps $STEPS"
  [ -z "$EVAL_EVERY" ] || cmd+=" --eval-every $EVAL_EVERY"
  [ -z "$EVAL_EPISODES" ] || cmd+=" --eval-episodes $EVAL_EPISODES"
  if [ "$COMPILE" = 1 ] && [ "$algo" = iql ]; then cmd+=" --compile"; fi
  [ -f "$dir/checkpoint.pt" ] && cmd+=" --resume"
  echo "$cmd"
}

stacked_job() {  # env reward n_seeds experts -> one iql.py --seeds 0 .. N-1 line (unless all done)
  local env=$1 reward=$2 n=$3 k=$4 line seeds="" s todo=0
  for ((s = 0; s < n; s++)); do
    line=$(job iql "$env" "$reward" "$s" "$k" 2> /dev/null)
    [ -n "$line" ] && todo=1
    seeds+=" $s"
  done
  [ "$todo" = 1 ] || { echo "skip (finished): $env $reward, $n seeds" >&2; return; }
  line=$(job_line iql "$env" "$reward" 0 "$k")
  echo "${line/--seed 0/--seeds$seeds}"
}

suite_jobs() {  # suite -> job lines
  local suite=$1 algos envs rewards seeds ks a e r s k
  case "$suite" in
    offline) algos=${ALGOS:-iql} envs=${ENVS:-mujoco,adroit,antmaze} seeds=${SEEDS:-10}
      rewards=${REWARDS:-oracle,ot,temporalOT,segMatch,minDist} ks=1 ;;
    experts) algos=${ALGOS:-iql} envs=${ENVS:-mujoco,adroit,antmaze} seeds=${SEEDS:-5}
      rewards=${REWARDS:-ot,temporalOT,segMatch,minDist} ks=$EXPERTS ;;
    online) algos=${ALGOS:-drqv2} envs=${ENVS:-metaworld} seeds=${SEEDS:-5}
      rewards=${REWARDS:-oracle,ot,temporalOT,segMatch} ks=1 ;;
  esac
  for a in ${algos//,/ }; do
    if [ "$a" = drqv2 ] && [ ! -f "$ROOT/drqv2.py" ]; then
      die "drqv2.py is not in this checkout yet (the online suite needs it)"
    fi
    for e in $(expand_envs "$envs" | tr , ' '); do
      for r in ${rewards//,/ }; do
        for k in ${ks//,/ }; do
          if [ "$STACK" = 1 ] && [ "$a" = iql ]; then stacked_job "$e" "$r" "$seeds" "$k"; continue; fi
          for ((s = 0; s < seeds; s++)); do job "$a" "$e" "$r" "$s" "$k"; done
        done
      done
    done
  done
}

quick_online_job() {  # --quick: one short state-based MetaWorld run
  local steps=${QUICK_ONLINE_STEPS:-15000} dir="$OUT/button-press-topdown-v3__drqv2__segMatch__0"
  if finished "$dir"; then echo "skip (finished): $dir" >&2; return; fi
  local cmd="$PYTHON drqv2.py --task button-press-topdown-v3 --obs state --reward segMatch"
  cmd+=" --seed 0 --out $OUT --threads 1 --steps $steps --eval-every $((steps / 2))"
  cmd+=" --eval-episodes ${EVAL_EPISODES:-10}"
  [ -f "$dir/checkpoint.pt" ] && cmd+=" --resume"
  echo "$cmd"
}

REPRO_ENVS="hopper-medium-replay-local,hopper-medium-local,walker2d-medium-replay-local,"
REPRO_ENVS+="walker2d-medium-local"
cpu_repro_jobs() {  # part 1 (K = 1), part 2 (K = 10), then halfcheetah; --envs/--rewards subset
  local want e r k rewards=${REWARDS:-oracle,ot,temporalOT,segMatch,minDist}
  want=",$(expand_envs "${ENVS:-$REPRO_ENVS,halfcheetah-medium-local}"),"
  for e in ${REPRO_ENVS//,/ } hopper-medium-replay-local/10 walker2d-medium-replay-local/10 \
    halfcheetah-medium-local; do
    k=1
    [[ "$e" == */10 ]] && e=${e%/10} k=10
    [[ "$want" == *",$e,"* ]] || continue
    for r in ${rewards//,/ }; do
      [ "$k" = 1 ] || [ "$r" != oracle ] || continue  # K experts change no true reward
      stacked_job "$e" "$r" "$SEEDS" "$k"
    done
  done
}

all_jobs() {
  if [ "$SUITE" = cpu-repro ]; then
    cpu_repro_jobs
  elif [ "$QUICK" = 1 ]; then
    suite_jobs offline; quick_online_job
  elif [ "$SUITE" = all ]; then
    suite_jobs offline; suite_jobs experts
    if [ -f "$ROOT/drqv2.py" ]; then suite_jobs online
    else echo "run_all.sh: drqv2.py is not in this checkout yet: the online suite is left out" >&2; fi
  else
    suite_jobs "$SUITE"
  fi
}

# ----- launchers -----
sbatch_script() {  # job-list file -> the sbatch script of one array, one task per line
  local list=$1 n
  n=$(wc -l < "$list")
  echo "#!/usr/bin/env bash"
  echo "#SBATCH --job-name=otirl-min"
  echo "#SBATCH --array=0-$((n - 1))"
  echo "#SBATCH --cpus-per-task=$CPUS"
  [ -z "$PARTITION" ] || echo "#SBATCH --partition=$PARTITION"
  [ -z "$TIME" ] || echo "#SBATCH --time=$TIME"
  [ -z "$MEM" ] || echo "#SBATCH --mem=$MEM"
  [ -z "$GRES" ] || echo "#SBATCH --gres=$GRES"
  echo "#SBATCH --output=$OUT/logs/slurm-%A_%a.log"
  echo "cd $ROOT"
  echo "[ -f .venv/bin/activate ] && . .venv/bin/activate"
  echo "export OMP_NUM_THREADS=$CPUS MUJOCO_GL=\${MUJOCO_GL:-egl}"
  echo "eval \"\$(sed -n \"\$((SLURM_ARRAY_TASK_ID + 1))p\" $list)\""
}

CHILDREN=()
stop_children() {
  echo "run_all.sh: interrupted, stopping ${#CHILDREN[@]} run(s)" >&2
  for pid in "${CHILDREN[@]}"; do kill -- "-$pid" 2>/dev/null || kill "$pid" 2>/dev/null; done
  wait
  exit 130
}

run_local() {  # job-list file: at most $JOBS runs at once, one thread each
  local list=$1 i=0 line log status=$OUT/logs/status.txt
  : > "$status"
  trap stop_children INT TERM
  while IFS= read -r line; do
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
    i=$((i + 1))
    log="$OUT/logs/job_$i.log"
    echo "[$i/$(wc -l < "$list")] $line" >&2
    setsid bash -c "OMP_NUM_THREADS=1 $line > '$log' 2>&1; echo \"\$? $log $line\" >> '$status'" &
    CHILDREN+=($!)
  done < "$list"
  wait
  trap - INT TERM
  report "$status"
}

report() {  # the failed runs, with their log's last line; exit status 1 if any failed
  local failed
  failed=$(awk '$1 != 0' "$1")
  if [ -z "$failed" ]; then echo "run_all.sh: all $(wc -l < "$1") run(s) finished" >&2; return 0; fi
  echo "run_all.sh: $(echo "$failed" | wc -l) run(s) failed:" >&2
  while read -r code log cmd; do
    echo "  exit $code: $cmd" >&2
    echo "    $(tail -n 1 "$log")  ($log)" >&2
  done <<< "$failed"
  return 1
}

# ----- main -----
mkdir -p "$OUT/logs"
LIST="$OUT/logs/jobs.txt"
all_jobs > "$LIST.tmp" || exit 2
mv "$LIST.tmp" "$LIST"

if [ "$DRY" = 1 ]; then
  if [ "$LAUNCHER" = slurm ]; then sbatch_script "$LIST"; else cat "$LIST"; fi
  exit 0
fi
[ "$QUICK" = 1 ] && echo "run_all.sh --quick: a SMOKE-SCALE budget ($STEPS updates, $SEEDS seed):" \
  "it shows the pipeline end to end, not the paper's numbers (README: Reproducing the paper)." >&2
if [ ! -s "$LIST" ]; then
  echo "run_all.sh: nothing to run (every run is finished)" >&2
elif [ "$LAUNCHER" = slurm ]; then
  sbatch_script "$LIST" > "$OUT/logs/run_all.sbatch"
  command -v sbatch > /dev/null || die "sbatch not found; the script is $OUT/logs/run_all.sbatch"
  sbatch --parsable "$OUT/logs/run_all.sbatch" || die "sbatch failed"
  exit 0
fi
prebuild_local_datasets() {  # build missing -local datasets once, before parallel runs need them
  local env
  for env in $(grep -o -- '--env [^ ]*-local' "$1" | cut -d' ' -f2 | sort -u); do
    "$PYTHON" -c 'import sys, offline_data; offline_data.load_dataset(sys.argv[1])' "$env" \
      || die "could not build $env"
  done
}

FAILED=0
[ ! -s "$LIST" ] || prebuild_local_datasets "$LIST"
[ ! -s "$LIST" ] || run_local "$LIST" || FAILED=1
"$PYTHON" results.py --out "$OUT" > /dev/null && echo "run_all.sh: tables in $OUT/tables," \
  "figures in $OUT/figures" >&2 && cat "$OUT"/tables/*.md 2>/dev/null | grep -v '^$' >&2
[ "$QUICK" = 1 ] && echo "run_all.sh --quick: smoke scale only. Paper-scale commands: README" \
  "'Reproducing the paper' (e.g. --suite offline --algo iql --seeds 10, 1M updates per run)." >&2
exit "$FAILED"
