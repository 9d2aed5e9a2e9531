#!/usr/bin/env bash
# The whole road to a policy that drives the simulated robot, on this machine:
# scripted TransferCube demonstrations with camera frames → M²Tok tokenizer → the small
# VLA (tools/vla/train.py) → conversion → m2tokd serving it to the simulated robot in
# real time at 50 Hz over shared memory, on seeds never used for training.
#
# TASK [transfer_cube] is the scene and script: "transfer_cube" or "insertion" (instruction
# "insert the peg into the socket"; demonstrations, tokenizer, VLA and evaluation all on it).
# INIT [none] warm-starts the VLA from a trained model directory (e.g. a TransferCube
# policy's vla/model for Insertion: its vision and LM; the action rows are relearnt for the
# new tokenizer's codes) instead of make_tiny's random init; a model file (INIT=models/transfer_cube.gguf)
# is turned back into such a directory first (vla/from_gguf.py, in POLICY_DIR/init-gguf).
# Sizes and lengths come from the environment (defaults in brackets): EPISODES [150]
# demonstrations from seed 0 and DART_EPISODES [120] from seed 100 with the executed joints
# perturbed by DART_NOISE [0.02] rad (the recorded actions are the clean script's: the way
# back to the demonstrated path), FRAMES_EVERY [5] steps per rendered frame, TOK_STEPS [1500; 6000 absolute]
# tokenizer steps of TOK_BATCH [1024] chunks, VLA_STEPS [4000] VLA steps at BATCH [16] and VLA_LR [1e-3] (in bfloat16 autocast unless VLA_BF16 [1] is 0: vla.train --bf16),
# then VLA_MORE [none] continuations, e.g. "2500 3500 3500" (the shipped policy's: each that many steps
# warm-started from the one before at VLA_MORE_LR [5e-4], in vla-more1, vla-more2, ...), with CODE_NOISE [0.25] of the
# fed-back answer codes replaced by random ones (vla.train --code-noise), DAGGER_ROUNDS [1] DAgger rounds
# of DAGGER_EPISODES [0] episodes each and DAGGER_STEPS [1200] fine-tuning steps at DAGGER_LR [3e-4] after
# each, collected at DAGGER_DELAYS [2] ticks of fixed chunk delay (per round, the last repeating),
# and DAGGER_FOCUS [0] more episodes per round (a list like DAGGER_DELAYS) on seeds whose objects
# start where the policy fails, below DAGGER_FOCUS_BELOW ["cube y=0.47"] (sim/pick_seeds.py, from
# seed 3500 on, never an evaluation seed; sim/outcome_by_pose.py shows where that is)
# (the shipped policy's: 4 rounds of 120 episodes and 3000 steps at delays "2 2 3 3", the fourth with
# 130 focus episodes at cube y < 0.47 m, DAGGER_FOCUS="0 0 0 130"; README "DAgger"), EVAL_EPISODES [50] closed-loop
# episodes from seed EVAL_SEED [1000], CHUNK_LEN [8] action steps per chunk (SPEC's; up to 64, e.g. 16 with TOK_STEPS 3000 and
# TOK_BATCH 512, the README's 16-step rows) and DOWN_BLOCKS [1] halvings in the tokenizer (8 steps →
# 4 latent steps, 64 action tokens per answer: at 2 halvings the re-planned replays solve 4 of 10).
# The tokenizer's replay bound varies with its training seed (7/10 and 2/10 for two seeds of the
# same recipe): read it below before training the VLA on it.
# PRETRAIN_VISION [0] steps of teaching the init's vision tower where the cube is before the VLA
# trains (vla.pretrain_vision on sim/cube_frames.py frames of seeds 2000-3499, never the
# evaluation's; a stand-in for a pretrained SigLIP and a deviation from training from scratch;
# 1000 is the README's row; TransferCube only).
# REPRESENTATION [to_qpos] is what an action chunk is: "to_qpos" (the commands less the joints
# measured at the chunk's start, served with the runtime's qpos_now anchor) or "absolute" (the
# commanded joints themselves, served with anchor none: a deviation, the README says why).
# DECODE [parallel] is how the VLA decodes its answer: "parallel" (one LM pass, zeroed action
# inputs, bidirectional within the answer: vla/reference.py) or "autoregressive" (SPEC's greedy
# decoding, one pass per token, trained with CODE_NOISE). Everything lands in POLICY_DIR [target/policy]; a stage whose output exists is skipped (delete
# it to redo). SHIP_MODEL [0]: 1 copies the converted policy to models/transfer_cube.gguf, the
# file tools/demo.sh serves by default (F32 where it is at most 30 MB, else Q8_0); for
# TASK=insertion, models/insertion.gguf.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh --sim
dir=$(realpath -m "${POLICY_DIR:-target/policy}")
task=${TASK:-transfer_cube}
case "$task" in
    transfer_cube) instruction="transfer the cube to the other arm" ;;
    insertion) instruction="insert the peg into the socket" ;;
    *) echo "train_policy: TASK must be transfer_cube or insertion, not $task" >&2; exit 2 ;;
esac
if [ "$task" != transfer_cube ] && [ "${PRETRAIN_VISION:-0}" -gt 0 ]; then
    echo "train_policy: PRETRAIN_VISION teaches where the cube is (TransferCube only); for $task use INIT" >&2
    exit 2
fi
episodes=${EPISODES:-150}
dart_episodes=${DART_EPISODES:-120}
bin=target/release
mkdir -p "$dir"
chunk_len=${CHUNK_LEN:-8}
down_blocks=${DOWN_BLOCKS:-1}
if [ $((chunk_len % (1 << down_blocks))) -ne 0 ] || [ "$chunk_len" -gt 64 ]; then
    echo "train_policy: CHUNK_LEN ($chunk_len) must be a multiple of 2^DOWN_BLOCKS and at most 64" >&2
    exit 2
fi
M2TOK="{\"down_blocks\": $down_blocks, \"codes\": 32, \"chunk_len\": $chunk_len}"
decode=${DECODE:-parallel}
representation=${REPRESENTATION:-to_qpos}
case "$representation" in
    # The chunks m2tok.data writes, and the tokenizer's per-sample anchor offset (to_qpos only).
    to_qpos) chunk_flags=(--to-qpos) tok_flags=(--anchor-noise 0.1) anchor=qpos_now tok_steps=1500 ;;
    absolute) chunk_flags=() tok_flags=() anchor=none tok_steps=6000 ;;
    *) echo "train_policy: REPRESENTATION must be to_qpos or absolute, not $representation" >&2; exit 2 ;;
esac
precision=()
[ "${VLA_BF16:-1}" = 1 ] && precision=(--bf16)
case "$decode" in
    parallel) feedback=() ;;
    autoregressive) feedback=(--code-noise "${CODE_NOISE:-0.25}") ;;
    *) echo "train_policy: DECODE must be parallel or autoregressive, not $decode" >&2; exit 2 ;;
esac

echo "== demonstrations ($episodes $task episodes, a frame every ${FRAMES_EVERY:-5} steps)"
if [ ! -f "$dir/demos/${task}_summary.json" ]; then
    MUJOCO_GL=egl .venv-sim/bin/python tools/sim/aloha_demos.py "$dir/demos" --task "$task" --episodes "$episodes" --seed 0 \
        --frames-every "${FRAMES_EVERY:-5}" | tail -1
fi
if [ "$dart_episodes" -gt 0 ] && [ ! -f "$dir/demos-dart/${task}_summary.json" ]; then
    MUJOCO_GL=egl .venv-sim/bin/python tools/sim/aloha_demos.py "$dir/demos-dart" --task "$task" --episodes "$dart_episodes" \
        --seed 100 --frames-every "${FRAMES_EVERY:-5}" --noise "${DART_NOISE:-0.02}" | tail -1
fi
demos=("$dir"/demos/*.hdf5)
if [ "$dart_episodes" -gt 0 ]; then demos+=("$dir"/demos-dart/*.hdf5); fi

echo "== M²Tok tokenizer"
if [ ! -f "$dir/tokenizer/m2tok.safetensors" ]; then
    # Chunks relative to the joints measured at their first step (what the runtime's
    # qpos_now anchor reproduces), not the released in-chunk deltas (vla/train.py says why).
    # to_qpos: the demonstrations of seeds 0–49 (the tokenizer measured in the README saw
    # those); absolute: every demonstration, clean and DART (the README's absolute rows).
    tok_demos=("$dir"/demos/"${task}"_00[0-4]?.hdf5)
    [ "$representation" = absolute ] && tok_demos=("${demos[@]}")
    (cd tools && ../.venv/bin/python -m m2tok.data "$dir/chunks" "${tok_demos[@]}" --k "$chunk_len" \
        --val 0.1 "${chunk_flags[@]}")
    # Deviations from the released recipe, both needed here: lr 1e-3 (at 5e-5 nothing
    # trains in this budget) and dead-code restarts every 20 steps (without them 2–4 of
    # 16 codes per head stay in use and the reconstructed demonstrations fail).
    # A latent step per 2 action steps, 8 heads × 32 codes each (the tiny widths otherwise):
    # at 2 steps × 16 codes per 8-step chunk the reconstruction (0.025 rad RMS) fails every
    # replay, and so does one latent step per 4 action steps of a 16-step chunk. Two more
    # deviations: a cosine schedule, and chunks relative to a perturbed anchor (one N(0, 0.1²)
    # rad offset per joint and sample), without which a policy's correcting chunks fall
    # outside what the tokenizer reconstructs (re-targeted replays 0/10 → 10/10 with it).
    (cd tools && ../.venv/bin/python -m m2tok.train --data "$dir/chunks/train.npy" --out "$dir/tokenizer" --tiny \
        --config "$M2TOK" --steps "${TOK_STEPS:-$tok_steps}" --batch "${TOK_BATCH:-1024}" --lr 1e-3 --threads 2 --codebook-restart 20 \
        --representation "$representation" --val "$dir/chunks/val.npy" --val-every 250 --schedule cosine \
        "${tok_flags[@]}") | tail -2
fi

echo "== tokenizer error per episode phase on its held-out demonstrations (fast motion first)"
(cd tools && ../.venv/bin/python -m m2tok.phase_error "$dir/tokenizer" --episodes $(../.venv/bin/python -c \
    "import json,sys; print(' '.join(json.load(open(sys.argv[1]))['val']))" "$dir/chunks/split.json"))

echo "== replay bound: demonstrations replayed through each representation and the tokenizer"
(cd tools && ../.venv/bin/python -m m2tok.replay_targets "$dir/replay" $(ls "$dir"/demos/*.hdf5 | head -10) \
    --m2tok "$dir/tokenizer" --k "$chunk_len" >/dev/null)
# Open loop and re-targeted at the measured joints, exactly and through the tokenizer.
MUJOCO_GL=egl .venv-sim/bin/python tools/sim/replay_chunks.py "$dir/replay" --m2tok "$dir/tokenizer" --k "$chunk_len" --task "$task" \
    2> >(grep -v GLFW >&2)

# convert_policy MODEL_DIR OUT.gguf TYPE_FLAGS...: the trained model as the runtime's file; an
# existing one is kept only while it is newer than the model (a run re-entered with another
# continuation or DAgger round has a new final model) and this runtime still reads it (verify).
convert_policy() {
    local model=$1 out=$2
    shift 2
    { [ "$out" -nt "$model/vla.json" ] && $bin/m2tok-model verify "$out" >/dev/null 2>&1; } ||
        $bin/m2tok-model convert --m2tok "$model/m2tok.safetensors" --lm "$model/lm" \
        --vision "$model/vision" --projectors "$model/projectors.safetensors" --tokenizer "$model/tokenizer.json" \
        --chunk-len "$chunk_len" --decode "$decode" --anchor "$anchor" --out "$out" "$@" >/dev/null
}
# vla_train INIT OUT STEPS LR VAL_EVERY [EPISODE_FILE...]: the VLA trained on the demonstrations (and
# any extra episodes) with this run's tokenizer, decoding, precision and targets.
vla_train() {
    local init=$1 out=$2 steps=$3 lr=$4 val_every=$5
    shift 5
    (cd tools && ../.venv/bin/python -m vla.train --init "$init" --m2tok "$dir/tokenizer/m2tok.safetensors" \
        --data "${demos[@]}" "$@" --out "$out" --steps "$steps" --batch "${BATCH:-16}" --lr "$lr" --val 0.1 \
        --val-every "$val_every" --threads 2 --text-bin "../$bin/m2tok-text" --decode "$decode" "${feedback[@]}" \
        "${precision[@]}" --targets "$representation") 2> >(tail -c 2000 >&2)
}

echo "== VLA"
if [ ! -f "$dir/vla/model/vla.json" ]; then
    [ -f "$dir/init/vla.json" ] || (cd tools && ../.venv/bin/python -m vla.make_tiny "$dir/init" --small --seed 1 \
        --m2tok "$M2TOK")
    init="$dir/init"
    if [ -n "${INIT:-}" ]; then
        init=$(realpath "$INIT")  # before any cd: INIT is relative to the repository
        if [ "${init%.gguf}" != "$init" ]; then
            [ -f "$dir/init-gguf/vla.json" ] || (cd tools && ../.venv/bin/python -m vla.from_gguf "$init" \
                "$dir/init-gguf") 2> >(grep -v 'Writing model' >&2)
            init="$dir/init-gguf"
        fi
    elif [ "${PRETRAIN_VISION:-0}" -gt 0 ]; then
        [ -f "$dir/cube_frames.npz" ] || MUJOCO_GL=egl .venv-sim/bin/python tools/sim/cube_frames.py \
            "$dir/cube_frames.npz" --seed 2000 --count 1500 2> >(grep -v GLFW >&2)
        [ -f "$dir/init-seen/pretrain_vision.json" ] || (cd tools && ../.venv/bin/python -m vla.pretrain_vision \
            --init "$dir/init" --frames "$dir/cube_frames.npz" --out "$dir/init-seen" --steps "$PRETRAIN_VISION" \
            --threads 2) 2> >(tail -c 2000 >&2)
        init="$dir/init-seen"
    fi
    vla_train "$init" "$dir/vla" "${VLA_STEPS:-4000}" "${VLA_LR:-1e-3}" 250
fi
m="$dir/vla/model" run_json="$dir/vla/run.json"
# VLA_MORE: each continuation warm-starts from the one before (a new warm-up and cosine
# decay at VLA_MORE_LR), the way the shipped policy was trained (README: "Training time").
stage=0
for more_steps in ${VLA_MORE:-}; do
    stage=$((stage + 1))
    out="$dir/vla-more$stage"
    echo "== VLA, continuation $stage: $more_steps steps from $m"
    if [ ! -f "$out/model/vla.json" ]; then
        vla_train "$m" "$out" "$more_steps" "${VLA_MORE_LR:-5e-4}" 500
    fi
    m="$out/model" run_json="$out/run.json"
done
echo "== the policy's chunk error on held-out episodes, teacher-forced and decoding freely (every 10th sample)"
(cd tools && ../.venv/bin/python -m vla.chunk_error "$m" "$run_json" --free 10 \
    --text-bin "../$bin/m2tok-text") 2>/dev/null
# DAgger (Ross et al. 2011), in rounds: the policy drives the simulated robot on new seeds
# (synchronously; half the episodes with the scripted expert playing half the chunks, so later
# phases are reached too), every state it is sent is labelled with the seed's scripted
# demonstration (sim.commands.NearestTickExpert: the demonstrated motion from the nearest
# demonstrated tick, coming back to the path over 16 ticks, at most 0.15 rad a chunk), and the
# policy is fine-tuned from itself on the demonstrations and every round's labelled states.
# An absolute policy drives as it is evaluated (ensembled, one observation in flight at the
# round's fixed DAGGER_DELAYS delay: the states real time visits, mostly 3 ticks late here); a
# to_qpos one plays whole chunks, as measured first.
dagger_episodes=${DAGGER_EPISODES:-0}
read -r -a dagger_delays <<< "${DAGGER_DELAYS:-2}"
read -r -a dagger_focus <<< "${DAGGER_FOCUS:-0}"
focus_seen=0  # focus seeds the rounds before took (each round's follow on from them)
dagger_data=()
for round in $(seq 1 "${DAGGER_ROUNDS:-1}"); do
    [ "$dagger_episodes" -gt 0 ] || break
    # Round 1 keeps the directory names of the one-round script before.
    tag=""
    [ "$round" -gt 1 ] && tag=$round
    first_seed=$((300 + (round - 1) * dagger_episodes))
    half=$((dagger_episodes / 2))
    delay=${dagger_delays[round - 1]:-${dagger_delays[-1]}}
    focus=${dagger_focus[round - 1]:-${dagger_focus[-1]}}
    # The round's collections (name:seed flags:expert mix): its seeds, then any focus seeds,
    # each half with the policy alone and half with the expert playing half the chunks.
    parts=("a:--seed $first_seed --episodes $half:0" "b:--seed $((first_seed + half)) --episodes $half:0.5")
    if [ "$focus" -gt 0 ]; then
        focus_seeds=$(MUJOCO_GL=egl .venv-sim/bin/python tools/sim/pick_seeds.py --task "$task" --from 3500 \
            --count $((focus_seen + focus)) --below "${DAGGER_FOCUS_BELOW:-cube y=0.47}" 2> >(grep -v GLFW >&2))
        IFS=, read -r -a picked <<< "$focus_seeds"
        picked=("${picked[@]:focus_seen}")
        focus_half=$((focus / 2))
        a_list=$(IFS=,; echo "${picked[*]:0:focus_half}") b_list=$(IFS=,; echo "${picked[*]:focus_half}")
        parts+=("focus-a:--seeds $a_list:0" "focus-b:--seeds $b_list:0.5")
        focus_seen=$((focus_seen + focus))
    fi
    dagger_flags=(--sync) how="whole chunks"
    [ "$representation" = absolute ] && dagger_flags=(--sync --delay "$delay" --ensemble 0.01) how="ensembled, ${delay}-tick delay"
    [ "$focus" -gt 0 ] && how="$how; and $focus episodes below ${DAGGER_FOCUS_BELOW:-cube y=0.47}"
    echo "== DAgger round $round: $dagger_episodes episodes of the policy's own states (seeds from $first_seed; $how), labelled by the script"
    if [ ! -f "$dir/vla-dagger$tag/model/vla.json" ]; then
        policy="$dir/policy-round$((round - 1))-f32.gguf"
        convert_policy "$m" "$policy" --type all=f32
        for part in "${parts[@]}"; do
            IFS=: read -r name seeds mix <<< "$part"
            rm -rf "$dir/dagger$tag-$name"
            # shellcheck disable=SC2086 # the part's seed flags are words
            tools/serve_closed_loop.sh "$policy" "$dir/dagger$tag-$name.log" $seeds --steps 400 --task "$task" \
                "${dagger_flags[@]}" --dagger "$dir/dagger$tag-$name" --expert-mix "$mix" --chunk-len "$chunk_len" |
                grep -c '^episode'
        done
    fi
    # Every round so far: DAgger's aggregated data set.
    for part in "${parts[@]}"; do
        dagger_data+=("$dir/dagger$tag-${part%%:*}"/*.hdf5)
    done
    if [ ! -f "$dir/vla-dagger$tag/model/vla.json" ]; then
        vla_train "$m" "$dir/vla-dagger$tag" "${DAGGER_STEPS:-1200}" "${DAGGER_LR:-3e-4}" 300 "${dagger_data[@]}"
    fi
    m="$dir/vla-dagger$tag/model"
done
for spec in "f32:--type all=f32" "q8_0:--type all=f32 --type lm=q8_0 --type embed=q8_0" \
    "q4_0:--type all=f32 --type lm=q4_0 --type embed=q8_0"; do
    name=${spec%%:*}
    # shellcheck disable=SC2086 # the spec's flags are words
    convert_policy "$m" "$dir/policy-$name.gguf" ${spec#*:}
done

eval_episodes=${EVAL_EPISODES:-50} eval_seed=${EVAL_SEED:-1000}
# Each episode's line, and the solved count named after its row.
rows() { grep -e "^episode" -e "^solved" | sed "s/^solved/$1: solved/"; }
# The real-time rows play the chunks as serve_closed_loop.sh's PLAYBACK says: an absolute
# policy's by temporal ensembling, a to_qpos one's newest chunk (each row's line names it);
# the robot sends its next observation on the tick its answer lands (closed_loop.py's default).
echo "== closed loop through m2tokd ($eval_episodes held-out seeds from $eval_seed; real time, and synchronous)"
for run in f32 q8_0 q4_0 f32:--sync; do
    name=${run%%:*}
    mode=${run#*:}
    [ "$mode" = "$run" ] && mode=""
    tag=$name${mode:+-sync}
    # The real-time F32 loop keeps every 10th observation it sends, for the agreement below.
    record=()
    [ "$tag" = f32 ] && record=(--record "$dir/recorded-f32.npz")
    tools/serve_closed_loop.sh "$dir/policy-$name.gguf" "$dir/m2tokd-$tag.log" \
        --episodes "$eval_episodes" --seed "$eval_seed" --steps 400 --task "$task" \
        --instruction "$instruction" $mode "${record[@]}" --json "$dir/closed_loop-$tag.json" | rows "$tag" || true
done
echo "== the PyTorch reference policy in-process and synchronously, on the same seeds"
MUJOCO_GL=egl .venv-sim/bin/python tools/sim/closed_loop.py --torch "$m" --episodes "$eval_episodes" \
    --seed "$eval_seed" --steps 400 --task "$task" --instruction "$instruction" --json "$dir/closed_loop-torch.json" \
    2> >(grep -v -e GLFW -e warnings.warn >&2) | rows torch || true
echo "== Rust against PyTorch on the observations recorded from the real-time F32 loop"
(cd tools && ../.venv/bin/python -m vla.agree_recorded "$m" "$dir/recorded-f32.npz" "$dir"/policy-{f32,q8_0,q4_0}.gguf \
    --bin "../$bin" --instruction "$instruction" --json "$dir/agree.json") 2> >(tail -c 2000 >&2) | tail -8
# SHIP_MODEL=1: the F32 policy becomes tools/demo.sh's default (models/transfer_cube.gguf;
# models/insertion.gguf for TASK=insertion),
# where it fits the repository's 30 MB per file; otherwise the Q8_0 one, if that fits.
if [ "${SHIP_MODEL:-0}" = 1 ]; then
    mkdir -p models
    shipped=""
    for name in f32 q8_0; do
        if [ "$(stat -c %s "$dir/policy-$name.gguf")" -le $((30 * 1024 * 1024)) ]; then
            cp "$dir/policy-$name.gguf" "models/$task.gguf"
            shipped=$name
            break
        fi
    done
    echo "== shipped: ${shipped:-nothing (every file is over 30 MB)}${shipped:+ policy-$shipped.gguf as models/$task.gguf}"
fi
