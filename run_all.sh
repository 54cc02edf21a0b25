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
# Every job line is checked first (run_plan.py: a bad value stops everything, exit 2). Runs finished
# with the same settings are skipped, started ones resume (--resume), a folder holding a run of
# other settings is named and left alone; a failed run is reported at the end with its log's last
# line and does not stop the others; Ctrl-C or a closed terminal (SIGHUP) stops the runs this script
# started. Each invocation logs to its own <out>/logs/<time>/ (a SLURM array: its own, fixed list).
set -uo pipefail
cd "$(dirname "$0")"
ROOT=$(pwd)

SUITE=offline ALGOS="" ENVS="" REWARDS="" SEEDS="" STEPS="" EXPERTS="" OUT=results METRIC="" OBS=""
SUITE_SET="" OUT_SET="" JOBS=1 DRY=0 LAUNCHER=local QUICK=0 STACK=0 COMPILE=0 OVERWRITE=""
EVAL_EVERY="" EVAL_EPISODES="" PYTHON=${PYTHON:-} PARTITION="" TIME="" CPUS=1 MEM="" GRES=""

usage() {
  sed -n '2,15p' "$0" | sed 's/^# \{0,1\}//'
  cat <<'EOF'
Flags: --suite {offline,online,experts,all,cpu-repro}
  --algo {iql,rebrac,rebrac-tuned,td3bc,drqv2}[,...]
  --envs LIST (ids or mujoco, adroit, antmaze, metaworld, local) --rewards LIST --seeds N
  --steps N --experts 1,5,10,20 (each K 1 to 20) --metric {cosine,euclidean} (offline)
  --obs {state,pixels} (online) --out DIR --jobs N --dry-run --launcher {local,slurm}
  --stack-seeds (IQL: all seeds of a cell in one process, iql_stacked.py --seeds)
  --overwrite (replace runs of other settings in the asked folders; default: left alone, exit 1)
  --compile (IQL, by iql_stacked.py: torch.compile the losses, ~10% faster after ~1 min; needs
    a C++ compiler)
  --partition P --time T --cpus-per-task C --mem M --gres G (SLURM) --eval-every N
  --eval-episodes N --quick
EOF
}
die() { echo "run_all.sh: error: $*" >&2; exit 2; }
q() {  # a word as the job lines hold it: single-quoted when it has more than [A-Za-z0-9_./=:,@+-]
  if [[ "$1" =~ ^[A-Za-z0-9_./=:,@+-]+$ ]]; then printf '%s' "$1"; else
    printf "'%s'" "${1//\'/\'\\\'\'}"; fi
}
note() { echo "run_all.sh: $*" >&2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --suite|--algo|--envs|--rewards|--seeds|--steps|--experts|--metric|--obs|--out|--jobs|\
    --launcher|--partition|--time|--cpus-per-task|--mem|--gres|--eval-every|--eval-episodes)
      [ $# -ge 2 ] || die "$1 needs a value"
      [ -n "${2//,/}" ] || die "$1 needs a value, got '$2'"
      # a newline would split a job line or end the #SBATCH block: shown escaped, on one line
      [[ "$2" != *[[:cntrl:]]* ]] \
        || die "$1 holds a control character ($(printf %q "$2")): give it without one" ;;
  esac
  case "$1" in
    --suite) SUITE=$2 SUITE_SET=1; shift ;;
    --algo) ALGOS=$2; shift ;;
    --envs) ENVS=$2; shift ;;
    --rewards) REWARDS=$2; shift ;;
    --seeds) SEEDS=$2; shift ;;
    --steps) STEPS=$2; shift ;;
    --experts) EXPERTS=$2; shift ;;
    --metric) METRIC=$2; shift ;;
    --obs) OBS=$2; shift ;;
    --out) OUT=$2 OUT_SET=1; shift ;;
    --jobs) JOBS=$2; shift ;;
    --dry-run) DRY=1 ;;
    --overwrite) OVERWRITE=1 ;;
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
LEARNERS=" iql rebrac rebrac-tuned td3bc drqv2 "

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

is_task() { [[ ",$METAWORLD" == *",${1%-v[23]}-v3,"* ]]; }  # a MetaWorld task (v2 or v3 name)

only() {  # tasks|datasets LIST -> the MetaWorld tasks, or the datasets, of a list of envs
  local e out=""
  for e in $(expand_envs "$2" | tr , ' '); do
    if is_task "$e"; then [ "$1" = tasks ] && out+="$e,"; else [ "$1" = datasets ] && out+="$e,"; fi
  done
  echo "${out%,}"
}

# ----- every flag checked before anything runs -----
check_int() { [[ "$2" =~ ^[1-9][0-9]*$ ]] || die "$1 must be an integer >= 1, got '$2'"; }
case "$SUITE" in
  offline|online|experts|all|cpu-repro) ;;
  *) die "--suite must be offline, online, experts, all or cpu-repro, got '$SUITE'" ;;
esac
case "$LAUNCHER" in local|slurm) ;; *) die "--launcher must be local or slurm" ;; esac
[ "$LAUNCHER" = local ] || [[ "$OUT$ROOT" != *[[:space:]]* ]] \
  || die "--launcher slurm: --out and the checkout's path must hold no spaces (#SBATCH lines" \
    "cannot quote them); got '$OUT'"
[[ "$PYTHON" != *[[:cntrl:]]* ]] \
  || die "\$PYTHON holds a control character ($(printf %q "$PYTHON")): give it without one"
case "$METRIC" in ""|cosine|euclidean) ;; *) die "--metric must be cosine or euclidean" ;; esac
case "$OBS" in ""|state|pixels) ;; *) die "--obs must be state or pixels" ;; esac
check_int --jobs "$JOBS"
check_int --cpus-per-task "$CPUS"
# the SLURM flags in SLURM's own forms: no value can end the #SBATCH block or run in the script
slurm_time='^(([0-9]+-)?[0-9]+(:[0-9]+){0,2}|INFINITE|UNLIMITED)$'  # M, M:S, H:M:S, D-H[:M[:S]]
[[ -z "$PARTITION" || "$PARTITION" =~ ^[A-Za-z0-9_.,-]+$ ]] \
  || die "--partition must be a name (or names, comma-separated) of [A-Za-z0-9_.,-]," \
    "got '$PARTITION'"
[[ -z "$TIME" || "$TIME" =~ $slurm_time ]] \
  || die "--time must be SLURM's MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM or D-HH:MM:SS, got '$TIME'"
[[ -z "$MEM" || "$MEM" =~ ^[0-9]+[KMGTkmgt]?$ ]] \
  || die "--mem must be a size such as 8G, 500M or 8000 (MB), got '$MEM'"
[[ -z "$GRES" || "$GRES" =~ ^[A-Za-z0-9_.,:-]+$ ]] \
  || die "--gres must be SLURM's name[:type][:count][,...] (such as gpu:1), got '$GRES'"
for flag in SEEDS STEPS EVAL_EVERY EVAL_EPISODES; do
  name=${flag,,}
  [ -z "${!flag}" ] || check_int "--${name//_/-}" "${!flag}"
done
for a in ${ALGOS//,/ }; do
  [[ "$LEARNERS" == *" $a "* ]] || die "--algo: unknown learner '$a' (choose from$LEARNERS)"
done
seen=","
for k in ${EXPERTS//,/ }; do
  check_int "--experts (each K)" "$k"
  [ "${#k}" -le 2 ] && [ "$k" -le 20 ] || die "--experts: K = $k is over 20, Fig. 4's largest" \
    "(the Adroit human sets hold 25 trajectories); a larger K on a larger dataset: iql.py or" \
    "rebrac.py --n-experts"
  [[ "$seen" != *",$k,"* ]] || die "--experts lists K = $k twice"
  seen+="$k,"
done
[ -z "$EXPERTS" ] || [ "$SUITE" = experts ] || [ "$SUITE" = all ] \
  || die "--experts belongs to --suite experts (or all), not --suite $SUITE"
EXPERTS=${EXPERTS:-1,5,10,20}
if [ "$QUICK" = 1 ] && [ -n "$SUITE_SET" ]; then
  die "--quick runs its own smoke suite: drop --suite $SUITE (or drop --quick)"
fi
has_drqv2=0 offline_algos=""
for a in ${ALGOS//,/ }; do if [ "$a" = drqv2 ]; then has_drqv2=1; else offline_algos+="$a,"; fi; done
offline_algos=${offline_algos%,}
case "$SUITE" in
  online)
    [ -z "$offline_algos" ] || die "--suite online runs drqv2 only, not --algo $offline_algos"
    [ -z "$METRIC" ] || die "--metric is for the offline learners (drqv2 has no --metric)"
    [ -z "$(only datasets "${ENVS:-metaworld}")" ] \
      || die "--suite online runs MetaWorld tasks, not $(only datasets "$ENVS")" ;;
  offline|experts)
    [ "$has_drqv2" = 0 ] || die "--suite $SUITE runs the offline learners; drqv2 is --suite online"
    [ -z "$OBS" ] || die "--obs is for the online suite (drqv2), not --suite $SUITE"
    [ -z "$(only tasks "${ENVS:-mujoco}")" ] \
      || die "--suite $SUITE runs datasets, not the MetaWorld tasks $(only tasks "$ENVS")" ;;
  cpu-repro)
    [ -z "$ALGOS$METRIC$OBS" ] || die "--suite cpu-repro fixes its learners (no --algo/--metric/--obs)"
    [ "$STACK$COMPILE" = 00 ] || note "--suite cpu-repro stacks and compiles IQL already" ;;
  all)
    [ -z "$METRIC" ] || note "--metric $METRIC: applied to the offline and experts suites only"
    [ -z "$OBS" ] || note "--obs $OBS: applied to the online suite only" ;;
esac
uses_iql=0  # --algo names iql, or the suite's default learner is iql
[[ ",$ALGOS," == *",iql,"* ]] && uses_iql=1
[ -z "$ALGOS" ] && [ "$SUITE" != online ] && uses_iql=1
for flag in --stack-seeds:$STACK --compile:$COMPILE; do
  [ "${flag#*:}" = 1 ] && [ "$SUITE" != cpu-repro ] || continue
  [ "$uses_iql" = 1 ] || die "${flag%%:*} is for IQL lines, and --algo has no iql"
  [ "${ALGOS:-iql}" = iql ] || note "${flag%%:*}: applied to the IQL lines only"
done

# ----- the project's environment, in every mode -----
# $PYTHON when the caller names one; else the activated venv; else $VENV (default .venv), set up
# by setup_env.sh (as run_tests.sh does) when it is missing. A missing package is one line.
if [ -z "$PYTHON" ]; then
  if [ -z "${VIRTUAL_ENV:-}" ]; then . ./setup_env.sh || exit 2; fi
  PYTHON=python
fi
MISSING=$("$PYTHON" -c 'import importlib.util as u
need = "torch numpy scipy h5py gymnasium mujoco metaworld tyro tensorboard tqdm matplotlib"
print(" ".join(m for m in need.split() if u.find_spec(m) is None))' 2>&1) \
  || die "cannot run '$PYTHON' (${MISSING##*$'\n'})"
[ -z "$MISSING" ] || die "the Python in use ($(command -v "$PYTHON")) lacks $MISSING: install" \
  "the project into it (pip install torch==2.13.0 && pip install -e .)"

if [ "$QUICK" = 1 ]; then  # smoke scale: the local hopper set, every reward, a short budget
  [ -n "$OUT_SET" ] || OUT=results/quick  # apart from results/cpu-repro's committed runs
  SUITE=offline ALGOS=${ALGOS:-iql} ENVS=${ENVS:-hopper-medium-replay-local} SEEDS=${SEEDS:-1}
  QUICK_ONLINE_STEPS=${STEPS:-15000}
  STEPS=${STEPS:-5000} EVAL_EVERY=${EVAL_EVERY:-2500} EVAL_EPISODES=${EVAL_EPISODES:-5}
  [ "$JOBS" = 1 ] && JOBS=2
fi

if [ "$SUITE" = cpu-repro ]; then  # the reduced-budget reproduction on this project's own data
  # IQL: 3 seeds stacked in one process per cell, --compile, 100k updates, eval 10k x 10 episodes.
  [ -n "$OUT_SET" ] || OUT=results/cpu-repro
  SEEDS=${SEEDS:-3} STEPS=${STEPS:-100000} STACK=1 COMPILE=1
  EVAL_EVERY=${EVAL_EVERY:-10000} EVAL_EPISODES=${EVAL_EPISODES:-10}
fi

# --out, or the first of its parents that exists, must be a folder (a file there: nothing could run)
up=$OUT
while [ ! -e "$up" ] && [ ! -L "$up" ] && [ "$(dirname "$up")" != "$up" ]; do
  up=$(dirname "$up")
done
[ ! -e "$up" ] || [ -d "$up" ] || die "--out $OUT: $up is a file, not a folder: name another" \
  "--out (or move the file away)"

# ----- the candidate job list: one command per line (run_plan.py then skips or resumes) -----
out_dir() {  # experts -> the --out of a run: Table 4's and K > 1 runs beside, not over, the rest
  local out=$OUT
  [ -z "$METRIC" ] || out="$OUT/$METRIC"
  [ "$1" = 1 ] || out="$out/K$1"
  echo "$out"
}

job_line() {  # algo env reward seed experts -> the command line
  local algo=$1 env=$2 reward=$3 seed=$4 k=$5 out script flags=""
  out=$(out_dir "$k")
  case "$algo" in
    iql) script=iql.py  # its speed variant (stacked seeds, --compile): iql_stacked.py
      [ "$STACK$COMPILE" = 00 ] || script=iql_stacked.py ;;
    rebrac) script=rebrac.py ;;
    rebrac-tuned) script=rebrac.py flags=" --preset tuned" ;;
    td3bc) script=rebrac.py flags=" --td3bc" ;;
    drqv2) script=drqv2.py out=$OUT flags=${OBS:+ --obs $OBS} ;;
  esac
  local target="--env $env"
  [ "$algo" = drqv2 ] && target="--task $env"
  local cmd="$(q "$PYTHON") $script $target --reward $reward --seed $seed --out $(q "$out")"
  cmd+=" --threads 1$flags"
  [ "$k" = 1 ] || cmd+=" --n-experts $k"
  [ -z "$METRIC" ] || [ "$algo" = drqv2 ] || cmd+=" --metric $METRIC"
  [ -z "$STEPS" ] || cmd+=" --steps $STEPS"
  [ -z "$EVAL_EVERY" ] || cmd+=" --eval-every $EVAL_EVERY"
  [ -z "$EVAL_EPISODES" ] || cmd+=" --eval-episodes $EVAL_EPISODES"
  if [ "$COMPILE" = 1 ] && [ "$algo" = iql ]; then cmd+=" --compile"; fi
  echo "$cmd"
}

stacked_job() {  # env reward n_seeds experts -> one iql_stacked.py --seeds 0 .. N-1 line
  local line seeds="" s
  for ((s = 0; s < $3; s++)); do seeds+=" $s"; done
  line=$(job_line iql "$1" "$2" 0 "$4")
  echo "${line/--seed 0/--seeds$seeds}"
}

suite_jobs() {  # suite -> job lines
  local suite=$1 algos envs rewards seeds ks a e r s k what
  case "$suite" in
    offline) algos=${offline_algos:-iql} envs=$(only datasets "${ENVS:-mujoco,adroit,antmaze}")
      seeds=${SEEDS:-10} rewards=${REWARDS:-oracle,ot,temporalOT,segMatch,minDist} ks=1 ;;
    experts) algos=${offline_algos:-iql} envs=$(only datasets "${ENVS:-mujoco,adroit,antmaze}")
      seeds=${SEEDS:-5} rewards=${REWARDS:-ot,temporalOT,segMatch,minDist} ks=$EXPERTS ;;
    online) algos=drqv2 envs=$(only tasks "${ENVS:-metaworld}") seeds=${SEEDS:-5}
      rewards=${REWARDS:-oracle,ot,temporalOT,segMatch} ks=1 ;;
  esac
  if [ -z "$envs" ]; then
    [ "$suite" = online ] && what="MetaWorld task" || what="dataset"
    note "--suite $SUITE: no $what in --envs: the $suite suite is left out"
  fi
  for a in ${algos//,/ }; do
    for e in ${envs//,/ }; do
      for r in ${rewards//,/ }; do
        for k in ${ks//,/ }; do
          if [ "$STACK" = 1 ] && [ "$a" = iql ]; then stacked_job "$e" "$r" "$seeds" "$k"; continue; fi
          for ((s = 0; s < seeds; s++)); do job_line "$a" "$e" "$r" "$s" "$k"; done
        done
      done
    done
  done
}

REPRO_ENVS="hopper-medium-replay-local,hopper-medium-local,walker2d-medium-replay-local,"
REPRO_ENVS+="walker2d-medium-local"
REPRO_TASK=door-open-v3  # online: one task on which the paper's OT, TemporalOT and Seg-match learn
REPRO_REBRAC=hopper-medium-replay-local  # ReBRAC where IQL's OT, TemporalOT and Min-Dist collapse
# Online at --preset cpu: first short Seg-match runs whose replay buffers pick the cost space
# (label_check.py); screening and the grid follow in the space it picks (README).
REPRO_COST_TASKS="stick-push-v3 basketball-v3 door-lock-v3"
# The space label_check.py picked by the README's rule (2026-12-18: mean Spearman with the dense
# return 0.46, against 0.21 raw cosine and 0.00 z-scored cosine).
REPRO_COST_SPACE="--cost-features state-z --metric euclidean"
# Two more IQL datasets (added 2026-12-22), so that a verdict rests on more than one collapse.
REPRO_EXTRA_ENVS="halfcheetah-medium-local,halfcheetah-medium-replay-local"
cpu_repro_jobs() {  # parts 1-3, K = 10 extra, ReBRAC, the cost-check runs, halfcheetah
  local want e r k line rewards=${REWARDS:-oracle,ot,temporalOT,segMatch,minDist}
  want="$REPRO_ENVS,$REPRO_EXTRA_ENVS,$REPRO_TASK,${REPRO_COST_TASKS// /,},${REPRO_SCREEN_TASKS// /,}"
  want=",$(expand_envs "${ENVS:-$want}"),"
  for e in ${REPRO_ENVS//,/ } hopper-medium-replay-local/10 "$REPRO_TASK" \
    walker2d-medium-replay-local/10 "$REPRO_REBRAC/rebrac" costs "$REPRO_REBRAC/td3bc" \
    ${REPRO_EXTRA_ENVS//,/ }; do
    k=1
    [[ "$e" == */10 ]] && e=${e%/10} k=10
    if [[ "$e" == */rebrac ]]; then  # OT and Seg-match first (the paper's contrast)
      offline_repro_jobs rebrac-tuned "${e%/rebrac}" "$want" ot segMatch temporalOT minDist oracle
      continue
    fi
    if [[ "$e" == */td3bc ]]; then  # Table 8, untuned; after the grid: "if compute remains"
      offline_repro_jobs td3bc "${e%/td3bc}" "$want" ot segMatch temporalOT minDist; continue
    fi
    if [ "$e" = costs ]; then
      cost_check_jobs "$want"; screening_jobs "$want"
      grid_jobs "$want" "$REPRO_GRID_TASK" online-grid oracle
      progress_screening_jobs "$want"
      grid_jobs "$want" "$REPRO_GRID2_TASK" online-grid-2 oracle dense; continue
    fi
    [[ "$want" == *",$e,"* ]] || continue
    for r in ${rewards//,/ }; do
      [ "$k" = 1 ] || [ "$r" != oracle ] || continue  # K experts change no true reward
      if ! is_task "$e"; then stacked_job "$e" "$r" "$SEEDS" "$k"; continue; fi
      [ "$r" != oracle ] || continue  # Table 12's oracle is borrowed; Min-Dist "fails" (§5.2)?
      line=$(OBS=state job_line drqv2 "$e" "$r" 0 1)
      echo "${line/ --compile/}"
    done
  done
}

offline_repro_jobs() {  # algo dataset want rewards... -> the rewards x seeds 0 .. N-1, in order
  local algo=$1 dataset=$2 want=$3 r s
  shift 3
  [[ "$want" == *",$dataset,"* ]] || return 0
  for r in "$@"; do
    [[ ",${REWARDS:-$r}," == *",$r,"* ]] || continue
    for ((s = 0; s < SEEDS; s++)); do job_line "$algo" "$dataset" "$r" "$s" 1; done
  done
}

cost_check_jobs() {  # want -> Seg-match, seed 0, --preset cpu, on the cost-check tasks
  local t line
  for t in $REPRO_COST_TASKS; do
    [[ "$1" == *",$t,"* ]] || continue
    line=$(OBS=state job_line drqv2 "$t" segMatch 0 1)
    echo "${line/ --compile/} --preset cpu"
  done
}

screening_jobs() {  # want -> Seg-match, seed 0, --preset cpu, 300k env steps, the chosen costs
  local t line
  for t in $REPRO_COST_TASKS; do
    [[ "$1" == *",$t,"* ]] || continue
    line=$(OBS=state STEPS=300000 job_line drqv2 "$t" segMatch 0 1)
    echo "${line/ --compile/} --preset cpu $REPRO_COST_SPACE"
  done
}

# The grid, on the task the README's screening rule picked (2026-12-18: stick-push-v3, the one
# screening run whose dense return rose by more than 10%), to 500k env steps: a 1M run would take
# ~126 min of one Intel Xeon core with the other busy (the screening ran 300k in 38 min), over the
# rule's 90. OT and Seg-match first (the paper's contrast), then TemporalOT and Min-Dist, seed by
# seed; then one oracle run (the success flag: no cost space, so a drqv2-h256 table of its own).
# In <out>/online-grid/: the screening's Seg-match seed 0 (300k) keeps its folder.
REPRO_GRID_TASK=stick-push-v3
REPRO_GRID_STEPS=500000
grid_jobs() {  # want task folder references... -> the four labelers x seeds, then each reference
  local want=$1 task=$2 folder=$3 pair r s line  # run (seed 0, no cost flags), --preset cpu
  shift 3
  [[ "$want" == *",$task,"* ]] || return 0
  for pair in "ot segMatch" "temporalOT minDist"; do
    for ((s = 0; s < SEEDS; s++)); do
      for r in $pair; do
        [[ ",${REWARDS:-$r}," == *",$r,"* ]] || continue
        line=$(OUT=$OUT/$folder OBS=state STEPS=$REPRO_GRID_STEPS job_line drqv2 "$task" "$r" "$s" 1)
        echo "${line/ --compile/} --preset cpu $REPRO_COST_SPACE"
      done
    done
  done
  for r in "$@"; do
    [[ ",${REWARDS:-$r}," == *",$r,"* ]] || continue
    line=$(OUT=$OUT/$folder OBS=state STEPS=$REPRO_GRID_STEPS job_line drqv2 "$task" "$r" 0 1)
    echo "${line/ --compile/} --preset cpu"
  done
}

# The second screening (added 2026-12-22, the README's rule, fixed before its runs): Table 12's
# tasks that the hand's path alone can do, OT and Seg-match (one labeler from each side of claim
# 5) in the grid's cost space, then MetaWorld's dense reward (a capacity reference, no cost
# space); seed 0, 150k env steps, in <out>/screening-150k/. stick-push-v3 and basketball-v3 enter
# the rule with the runs they have.
REPRO_SCREEN_TASKS="button-press-topdown-v3 door-open-v3 window-open-v3 door-lock-v3 lever-pull-v3"
REPRO_SCREEN_STEPS=150000
progress_screening_jobs() {  # want -> per task OT, Seg-match; then each task's dense run
  local t r r1 line
  for r in "ot segMatch" dense; do
    for t in $REPRO_SCREEN_TASKS; do
      [[ "$1" == *",$t,"* ]] || continue
      for r1 in $r; do
        [[ ",${REWARDS:-$r1}," == *",$r1,"* ]] || continue
        line=$(OUT=$OUT/screening-150k OBS=state STEPS=$REPRO_SCREEN_STEPS \
          job_line drqv2 "$t" "$r1" 0 1)
        line="${line/ --compile/} --preset cpu"
        [ "$r1" = dense ] || line+=" $REPRO_COST_SPACE"
        echo "$line"
      done
    done
  done
}

# The second grid, on the task the second screening's rule picked (applied 2026-12-22 once its
# labeler runs had ended): door-open-v3, mean success avg4 of its OT and Seg-match runs 45.0 (OT
# 90.0, Seg-match 0.0), then window-open-v3 10.0, button-press-topdown-v3 2.5, door-lock-v3,
# stick-push-v3 and basketball-v3 0 (lever-pull-v3 has no runs: its scripted policy never ends an
# episode in success, so no demo exists). 500k env steps, as the grid above: the fastest screening
# run (143.9 env steps/s) gives a 1M run of ~116 min, over the rule's 90. The four labelers x
# seeds, then the sparse oracle and the dense reward (seed 0), in <out>/online-grid-2/.
REPRO_GRID2_TASK=door-open-v3

quick_online_job() {  # --quick: one short state-based MetaWorld run, --preset cpu (hidden 256)
  local steps=${QUICK_ONLINE_STEPS:-15000}
  local cmd="$(q "$PYTHON") drqv2.py --task button-press-topdown-v3 --obs state --preset cpu"
  cmd+=" --reward segMatch --seed 0 --out $(q "$OUT") --threads 1 --steps $steps"
  cmd+=" --eval-every $((steps / 2))"
  echo "$cmd --eval-episodes ${EVAL_EPISODES:-10}"
}

all_jobs() {
  if [ "$SUITE" = cpu-repro ]; then
    cpu_repro_jobs
  elif [ "$QUICK" = 1 ]; then
    suite_jobs offline; quick_online_job
  elif [ "$SUITE" = all ]; then
    if [ -z "$ALGOS" ] || [ -n "$offline_algos" ]; then suite_jobs offline; suite_jobs experts
    else note "--suite all: no offline learner in --algo: the offline suites are left out"; fi
    if [ -z "$ALGOS" ] || [ "$has_drqv2" = 1 ]; then suite_jobs online
    else note "--suite all: drqv2 is not in --algo: the online suite is left out"; fi
  else
    suite_jobs "$SUITE"
  fi
}

# ----- launchers -----
sbatch_script() {  # job-list path [file to count] -> the sbatch script of one array, a task a line
  local list=$1 n
  n=$(wc -l < "${2:-$1}")
  echo "#!/usr/bin/env bash"
  echo "#SBATCH --job-name=otirl-min"
  echo "#SBATCH --array=0-$((n - 1))"
  echo "#SBATCH --cpus-per-task=$CPUS"
  [ -z "$PARTITION" ] || echo "#SBATCH --partition=$PARTITION"
  [ -z "$TIME" ] || echo "#SBATCH --time=$TIME"
  [ -z "$MEM" ] || echo "#SBATCH --mem=$MEM"
  [ -z "$GRES" ] || echo "#SBATCH --gres=$GRES"
  echo "#SBATCH --output=$(dirname "$list")/slurm-%A_%a.log"
  echo "cd $(q "$ROOT")"
  [ -z "${VIRTUAL_ENV:-}" ] || echo ". $(printf %q "$VIRTUAL_ENV/bin/activate")"
  echo "export OMP_NUM_THREADS=$CPUS MUJOCO_GL=\${MUJOCO_GL:-egl}"
  echo "eval \"\$(sed -n \"\$((SLURM_ARRAY_TASK_ID + 1))p\" $(q "$list"))\""
}

CHILDREN=()
stop_children() {  # exit status: 130 (Ctrl-C, SIGTERM) or 129 (SIGHUP: a closed terminal)
  trap '' PIPE  # a dropped ssh: the message below must not end this script before the kills
  echo "run_all.sh: interrupted, stopping ${#CHILDREN[@]} run(s)" >&2
  for pid in "${CHILDREN[@]}"; do kill -- "-$pid" 2>/dev/null || kill "$pid" 2>/dev/null; done
  wait
  exit "${1:-130}"
}

run_local() {  # job-list file: at most $JOBS runs at once, one thread each
  local list=$1 i=0 line log logs status
  logs=$(dirname "$list") status=$(dirname "$list")/status.txt
  : > "$status"
  trap stop_children INT TERM
  trap 'stop_children 129' HUP
  while IFS= read -r line; do
    while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n; done
    i=$((i + 1))
    log="$logs/job_$i.log"
    echo "[$i/$(wc -l < "$list")] $line" >&2
    # status.txt: "exit status<TAB>log<TAB>line" (a path may hold spaces)
    setsid bash -c "OMP_NUM_THREADS=1 $line > $(q "$log") 2>&1; printf '%s\t%s\t%s\n' \"\$?\" \
      $(q "$log") $(q "$line") >> $(q "$status")" &
    CHILDREN+=($!)
  done < "$list"
  wait
  trap - INT TERM HUP
  report "$status"
}

report() {  # the failed runs, with their log's last line; exit status 1 if any failed
  local failed
  failed=$(awk -F '\t' '$1 != 0' "$1")
  if [ -z "$failed" ]; then echo "run_all.sh: all $(wc -l < "$1") run(s) finished" >&2; return 0; fi
  echo "run_all.sh: $(echo "$failed" | wc -l) run(s) failed:" >&2
  while IFS=$'\t' read -r code log cmd; do
    echo "  exit $code: $cmd" >&2
    echo "    $(tail -n 1 "$log")  ($log)" >&2
  done <<< "$failed"
  return 1
}

prebuild_local_datasets() {  # build missing -local datasets once, before parallel runs need them
  local env
  for env in $(grep -o -- '--env [^ ]*-local' "$1" | cut -d' ' -f2 | sort -u); do
    "$PYTHON" -c 'import sys, offline_data; offline_data.load_dataset(sys.argv[1])' "$env" \
      || die "could not build $env"
  done
}

# ----- main -----
PLAN=$(mktemp) CANDIDATES=$(mktemp)
trap 'rm -f "$PLAN" "$CANDIDATES"' EXIT
all_jobs > "$CANDIDATES" || exit 2
"$PYTHON" run_plan.py ${OVERWRITE:+--overwrite} < "$CANDIDATES" > "$PLAN"
case $? in 0) LEFT=0 ;; 3) LEFT=1 ;; *) exit 2 ;; esac  # 3: runs of other settings left alone
LOGS="$OUT/logs/$(date +%Y%m%d-%H%M%S)-$$"  # one per invocation: no two running share a pid
LIST="$LOGS/jobs.txt"

if [ "$DRY" = 1 ]; then  # writes nothing: the list (or the sbatch script that would read it)
  if [ "$LAUNCHER" != slurm ]; then cat "$PLAN"; exit 0; fi
  echo "# --dry-run: at submission the job list is written to $LIST"
  sbatch_script "$LIST" "$PLAN"
  exit 0
fi
[ "$QUICK" = 1 ] && echo "run_all.sh --quick: a SMOKE-SCALE budget ($STEPS updates, $SEEDS seed):" \
  "it shows the pipeline end to end, not the paper's numbers (Reproducing the paper:" \
  "docs/reproduction.md)." >&2
FAILED=$LEFT
if [ ! -s "$PLAN" ] && [ "$LEFT" = 1 ]; then
  echo "run_all.sh: nothing ran: the runs asked for are in folders of other settings (named" \
    "above); write them to another --out, or replace those with --overwrite" >&2
elif [ ! -s "$PLAN" ]; then
  echo "run_all.sh: nothing to run (every run is finished)" >&2
else
  mkdir -p "$LOGS" && cp "$PLAN" "$LIST" && chmod a-w "$LIST"
  if [ "$LAUNCHER" = slurm ]; then
    sbatch_script "$LIST" > "$LOGS/run_all.sbatch"
    command -v sbatch > /dev/null || die "sbatch not found; the script is $LOGS/run_all.sbatch"
    sbatch --parsable "$LOGS/run_all.sbatch" || die "sbatch failed"
    exit 0
  fi
  prebuild_local_datasets "$LIST"
  run_local "$LIST" || FAILED=1
fi
if [ -d "$OUT" ] && "$PYTHON" results.py --out "$OUT" > /dev/null 2> "$CANDIDATES"; then
  echo "run_all.sh: tables in $OUT/tables, figures in $OUT/figures" >&2
  grep -h -v '^$' "$OUT"/tables/*.md >&2
fi
[ "$QUICK" = 1 ] && echo "run_all.sh --quick: smoke scale only. Paper-scale commands:" \
  "docs/reproduction.md (e.g. --suite offline --algo iql --seeds 10, 1M updates per run)." >&2
[ "$LEFT" = 0 ] || [ ! -s "$PLAN" ] || echo "run_all.sh: some runs asked for were left alone in" \
  "folders of other settings (named above): another --out, or --overwrite, runs them" >&2
exit "$FAILED"
