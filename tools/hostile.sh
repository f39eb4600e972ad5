#!/usr/bin/env bash
# Hostile-input table (issue 21): runs a built `vo` on some 300 bad inputs and faults across every
# subcommand and prints a markdown table to stdout:
#
#   | # | command / input | exit | first stderr line | verdict |
#
# verdict: ok; PANIC (`panicked at` or exit 101: a bug); SILENT-0 (exit 0 on an input that must be
# refused: a bug); HANG (killed after the per-case timeout). A case marked "any" may succeed
# (inputs vo accepts on purpose, e.g. a BOM or CRLF); it is only checked for panics.
#
# Usage: tools/hostile.sh path/to/vo SCRATCH_DIR > table.md
# Not part of `make test`; about 2-4 minutes on 2 cores. Needs python3 (to write binary inputs).
set -u

if [ $# -ne 2 ]; then
    echo "usage: $0 VO_BINARY SCRATCH_DIR" >&2
    exit 2
fi
VO=$(realpath "$1")
REPO=${VO_REPO:-$(cd "$(dirname "$0")/.." && pwd)}
mkdir -p "$2"
S=$(realpath "$2")
cd "$S" || exit 2
rm -rf ./* 2>/dev/null
LOGS=$S/logs
mkdir -p "$LOGS"
N=0
declare -A COUNT
PER_CASE_TIMEOUT=${HOSTILE_TIMEOUT:-60}

# row EXPECT DESC EXIT STDERR_FILE
row() {
    local expect=$1 desc=$2 rc=$3 err=$4 first verdict=ok
    # The error line when there is one (notes about the model or intrinsics may come first).
    first=$( (grep -m1 '^error' "$err" || grep -m1 -v '^\s*$' "$err") | cut -c1-150 | sed 's/|/\\|/g; s/`/'"'"'/g')
    if grep -q 'panicked at' "$err" || [ "$rc" = 101 ]; then
        verdict=PANIC
    elif [ "$rc" = 124 ] || [ "$rc" = 137 ]; then
        verdict=HANG
    elif [ "$expect" = fail ] && [ "$rc" = 0 ]; then
        verdict=SILENT-0
    fi
    desc=$(printf '%s' "$desc" | sed 's/|/\\|/g')
    COUNT[$verdict]=$((${COUNT[$verdict]:-0} + 1))
    echo "| $N | \`$desc\` | $rc | ${first:-(empty)} | $verdict |"
}

# case EXPECT DESC ARGS...: runs `vo ARGS...` (stdout to a log).
case_vo() {
    local expect=$1 desc=$2
    shift 2
    N=$((N + 1))
    timeout -k 5 "$PER_CASE_TIMEOUT" "$VO" "$@" >"$LOGS/$N.out" 2>"$LOGS/$N.err" </dev/null
    row "$expect" "$desc" $? "$LOGS/$N.err"
}

# case_sh EXPECT DESC SCRIPT: runs a bash snippet ($VO set) for redirections and faults.
case_sh() {
    local expect=$1 desc=$2 script=$3
    N=$((N + 1))
    VO=$VO timeout -k 5 "$PER_CASE_TIMEOUT" bash -c "$script" >"$LOGS/$N.out" 2>"$LOGS/$N.err" </dev/null
    row "$expect" "$desc" $? "$LOGS/$N.err"
}

# ---------------------------------------------------------------- fixtures
"$VO" synth --preset tiny --out world --seed 1 --quiet >/dev/null 2>&1 || {
    echo "vo synth failed: cannot build the fixtures" >&2
    exit 1
}
ODOM=$S/world/odometry
RAW=$S/world/raw
GT=$ODOM/poses/09.txt
cp -r "$REPO/tests/fixtures/run_tiny_v0" run
RUN=$S/run
NGT=$(wc -l <"$GT")
mkdir -p p
python3 - "$GT" p <<'EOF'
import math, os, random, struct, sys
gt, d = sys.argv[1], sys.argv[2]
rows = [l.split() for l in open(gt) if l.strip()]
n = len(rows)
def w(name, text, mode="w"):
    with open(os.path.join(d, name), mode) as f:
        f.write(text)
good = "".join(" ".join(r) + "\n" for r in rows)
w("good.txt", good)
w("empty.txt", "")
w("blank.txt", "\n \n\t\n")
w("binary.txt", bytes(random.Random(1).getrandbits(8) for _ in range(4096)), "wb")
w("cols11.txt", "".join(" ".join(r[:11]) + "\n" for r in rows))
w("cols14.txt", "".join(" ".join(r + ["1", "2"]) + "\n" for r in rows))
w("cols_mixed.txt", "".join(" ".join(r if i % 2 else r[:8]) + "\n" for i, r in enumerate(rows)))
for tag, val in [("nan", "nan"), ("NaN", "NaN"), ("inf", "inf"), ("neginf", "-inf"), ("1e400", "1e400")]:
    rr = [list(r) for r in rows]; rr[n // 2][3] = val
    w(f"{tag}.txt", "".join(" ".join(r) + "\n" for r in rr))
rr = [list(r) for r in rows]; rr[2][0] = "nan"
w("nan_rot.txt", "".join(" ".join(r) + "\n" for r in rr))
w("bom.txt", "\ufeff" + good)
w("crlf.txt", good.replace("\n", "\r\n"))
w("tabs.txt", good.replace(" ", "\t"))
w("trailing_ws.txt", good.replace("\n", "   \n"))
w("commas.txt", good.replace(" ", ","))
w("decimal_comma.txt", good.replace(".", ","))
w("no_final_newline.txt", good.rstrip("\n"))
w("header.txt", "r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz\n" + good)
w("comment.txt", "# a comment\n" + good)
w("hello.txt", "hello world\n")
w("latin1.txt", b"\xe9\xe8 1 2 3\n", "wb")
rr = [list(r) for r in rows]; rr[5][0] = str(float(rr[5][0]) * 1.01)
w("non_ortho.txt", "".join(" ".join(r) + "\n" for r in rr))
rr = [list(r) for r in rows]
for i in (0, 1, 2): rr[4][i] = str(-float(rr[4][i]))
w("reflection.txt", "".join(" ".join(r) + "\n" for r in rr))
rr = [list(r) for r in rows]
for i in (0, 1, 2, 4, 5, 6, 8, 9, 10): rr[3][i] = str(2 * float(rr[3][i]))
w("scaled_rot.txt", "".join(" ".join(r) + "\n" for r in rr))
w("zeros.txt", "".join("0 " * 11 + "0\n" for _ in rows))
w("one_line.txt", " ".join(rows[0]) + "\n")
w("two_lines.txt", "".join(" ".join(r) + "\n" for r in rows[:2]))
w("short.txt", "".join(" ".join(r) + "\n" for r in rows[: n // 2]))
w("long.txt", good + good)
w("duplicate_line.txt", "".join(" ".join(r) + "\n" for r in rows[:3] + rows[2:]))
w("hex.txt", good.replace("0.", "0x0."))
w("plus_sign.txt", " ".join("+" + x if not x.startswith("-") else x for x in rows[0]) + "\n")
w("exp_only.txt", " ".join(["1e"] * 12) + "\n")
w("double_minus.txt", " ".join(["--1"] * 12) + "\n")
w("denormal.txt", "".join(" ".join(r[:3] + ["1e-320"] + r[4:7] + ["1e-320"] + r[8:11] + ["1e-320"]) + "\n" for r in rows))
w("huge_t.txt", "".join(" ".join(r[:3] + ["1e160"] + r[4:]) + "\n" for r in rows))
w("straight_line.txt", "".join(f"1 0 0 0 0 1 0 0 0 0 1 {i}\n" for i in range(n)))
w("static.txt", "".join("1 0 0 0 0 1 0 0 0 0 1 0\n" for _ in range(n)))
w("very_long_line.txt", "1 " * 200000 + "\n")
w("many_lines.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n" * 300000)
w("idx13.txt", "".join(f"{i} " + " ".join(r) + "\n" for i, r in enumerate(rows)))
w("idx13_float.txt", "".join(f"{i}.5 " + " ".join(r) + "\n" for i, r in enumerate(rows)))
w("idx13_negative.txt", "".join(f"{i - 3} " + " ".join(r) + "\n" for i, r in enumerate(rows)))
w("idx13_dup.txt", "".join(f"{i // 2} " + " ".join(r) + "\n" for i, r in enumerate(rows)))
w("idx13_decreasing.txt", "".join(f"{n - i} " + " ".join(r) + "\n" for i, r in enumerate(rows)))
w("idx13_huge.txt", "".join(f"{i + 10**30} " + " ".join(r) + "\n" for i, r in enumerate(rows)))
def tum(stamps, q=(0, 0, 0, 1)):
    return "".join(f"{t} {i * 0.1} 0 {i} {q[0]} {q[1]} {q[2]} {q[3]}\n" for i, t in enumerate(stamps))
w("tum_good.txt", tum([0.1 * i for i in range(n)]))
w("tum_decreasing.txt", tum([10 - 0.1 * i for i in range(n)]))
w("tum_equal.txt", tum([1.0] * n))
w("tum_nan_stamp.txt", tum([0.1 * i for i in range(n - 1)] + ["nan"]))
w("tum_zero_quat.txt", tum([0.1 * i for i in range(n)], (0, 0, 0, 0)))
w("tum_nonunit_quat.txt", tum([0.1 * i for i in range(n)], (0, 0, 0, 2)))
w("tum_letters.txt", "a b c d e f g h\n" * 5)
w("tum_comment.txt", "# timestamp tx ty tz qx qy qz qw\n" + tum([0.1 * i for i in range(n)]))
EOF

mkdir -p frames frames_mixed frames_empty frames_trunc frames_text frames_one frames_gray
python3 - <<'EOF'
import struct, zlib
def png(path, w, h, color_type=2, depth=8, data=None):
    ch = {0: 1, 2: 3, 6: 4}[color_type] * (2 if depth == 16 else 1)
    raw = b"" if data is not None else b"".join(
        b"\x00" + bytes((x * 7 + y * 3) % 256 for x in range(w * ch)) for y in range(h))
    def chunk(t, d): return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xffffffff)
    out = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, color_type, 0, 0, 0))
    out += chunk(b"IDAT", zlib.compress(raw) if data is None else data) + chunk(b"IEND", b"")
    open(path, "wb").write(out)
    return out
for i in range(4):
    png(f"frames/{i:06}.png", 64, 32)
    png(f"frames_mixed/{i:06}.png", 64 if i % 2 else 48, 32)
    png(f"frames_gray/{i:06}.png", 64, 32, color_type=0)
good = png("frames_trunc/000000.png", 64, 32)
png("frames_trunc/000001.png", 64, 32)
open("frames_trunc/000002.png", "wb").write(good[: len(good) // 2])
open("frames_text/000000.png", "w").write("not a png\n")
open("frames_text/000001.png", "wb").write(b"")
png("frames_one/000000.png", 64, 32)
png("huge_header.png", 100000, 100000, data=b"")
png("rgba16.png", 64, 32, color_type=6, depth=16)
EOF

# Calibration files.
mkdir -p c
P2="P2: 30 0 32 0 0 30 16 0 0 0 1 0"
printf '%s\n' "$P2" >c/good.txt
printf '' >c/empty.txt
printf 'P2: 0 0 32 0 0 30 16 0 0 0 1 0\n' >c/fx0.txt
printf 'P2: nan 0 32 0 0 30 16 0 0 0 1 0\n' >c/nan.txt
printf 'P0: 30 0 32 0 0 30 16 0 0 0 1 0\n' >c/no_p2.txt
printf 'P2: 30 0 32\n' >c/short.txt
printf '\xef\xbb\xbf%s\n' "$P2" >c/bom.txt
printf '%s\r\n' "$P2" >c/crlf.txt
head -c 2000 /dev/urandom >c/binary.txt
printf 'P2: -30 0 32 0 0 30 16 0 0 0 1 0\n' >c/negative_f.txt

# npy predictions for eval-depth.
mkdir -p n
python3 - <<'EOF'
import struct
def npy(path, header, data=b"", magic=b"\x93NUMPY", ver=b"\x01\x00"):
    h = header.encode()
    pad = 64 - (len(magic) + 2 + 2 + len(h) + 1) % 64
    h = h + b" " * pad + b"\n"
    open(path, "wb").write(magic + ver + struct.pack("<H", len(h)) + h + data)
f32 = lambda k: struct.pack(f"<{k}f", *([5.0] * k))
npy("n/ok_shape_wrong_count.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4, 4), }", f32(16))
npy("n/fortran.npy", "{'descr': '<f4', 'fortran_order': True, 'shape': (1, 4, 4), }", f32(16))
npy("n/int32.npy", "{'descr': '<i4', 'fortran_order': False, 'shape': (1, 4, 4), }", f32(16))
npy("n/overflow.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (18446744073709551615, 4294967296, 4), }")
npy("n/zero_dim.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (0, 4, 4), }")
npy("n/reversed.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': )1, 4, 4(, }", f32(16))
npy("n/truncated_data.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4, 4), }", f32(5))
npy("n/nan.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4, 4), }", struct.pack("<16f", *([float("nan")] * 16)))
npy("n/bad_magic.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4, 4), }", f32(16), magic=b"\x93NUMPZ")
npy("n/version9.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4, 4), }", f32(16), ver=b"\x09\x00")
npy("n/two_dims.npy", "{'descr': '<f4', 'fortran_order': False, 'shape': (4, 4), }", f32(16))
open("n/empty.npy", "wb").write(b"")
open("n/header_only.npy", "wb").write(b"\x93NUMPY\x01\x00\xff\xff{'descr'")
EOF

# Run directories: corrupt checkpoints and configs (copies of the fixture run).
mk_run() { rm -rf "$1" && cp -r "$RUN" "$1"; }
mk_run r_state_trunc && head -c 100 run/checkpoint/state.json >r_state_trunc/checkpoint/state.json
mk_run r_state_empty && : >r_state_empty/checkpoint/state.json
mk_run r_model_trunc && head -c 1000 run/checkpoint/model.safetensors >r_model_trunc/checkpoint/model.safetensors
mk_run r_model_zero && : >r_model_zero/checkpoint/model.safetensors
mk_run r_model_random && head -c 172112 /dev/urandom >r_model_random/checkpoint/model.safetensors
mk_run r_no_model && rm r_no_model/checkpoint/model.safetensors
mk_run r_no_ckpt && rm -r r_no_ckpt/checkpoint
mk_run r_metrics_torn && head -c -7 run/metrics.csv >r_metrics_torn/metrics.csv
mk_run r_metrics_missing && rm r_metrics_missing/metrics.csv
mk_run r_validation_torn && printf '9,0.1' >>r_validation_torn/validation.csv
# A bare weights file whose config.json beside it is broken, field by field.
mkdir -p w
cp run/checkpoint/model.safetensors w/model.safetensors
cfg_variant() {
    mkdir -p "w/$1" && cp run/checkpoint/model.safetensors "w/$1/model.safetensors"
    python3 - "$RUN/config.json" "w/$1/config.json" "$2" <<'EOF'
import json, sys
src, dst, edit = sys.argv[1:]
c = json.load(open(src))
exec(edit)
open(dst, "w").write(json.dumps(c) if not isinstance(c, str) else c)
EOF
}
cfg_variant height_str 'c["loader"]["height"] = "abc"'
cfg_variant height_neg 'c["loader"]["height"] = -4'
cfg_variant height_zero 'c["loader"]["height"] = 0'
cfg_variant no_model 'del c["model"]'
cfg_variant frames_4 'c["loader"]["num_frames"] = 4'
cfg_variant width_mult_nan 'c["model"]["depth"]["width_mult"] = None'
cfg_variant arch_bogus 'c["model"]["depth"]["arch"] = "vgg99"'
cfg_variant not_json 'c = "{ this is not json"'
printf '\xef\xbb\xbf' >w/bom_prefix && cfg_variant bom 'c = open("w/bom_prefix", encoding="utf-8").read() + json.dumps(c)'
# Training config files.
mkdir -p t
printf '' >t/empty.json
printf '{"steps": 3, "loader": {"batch_size": }}\n' >t/syntax.json
printf '{"stepz": 3}\n' >t/unknown_field.json
printf '{"loader": {"height": "tall"}}\n' >t/wrong_type.json
printf '{"loader": {"height": 8}}\n' >t/too_small.json
printf '{"optimizer": {"lr": -1}}\n' >t/neg_lr.json
head -c 300 /dev/urandom >t/binary.json
printf '[1, 2, 3]\n' >t/array.json
printf '\xef\xbb\xbf{"steps": 1}\n' >t/bom.json
# A raw world with a NaN velodyne point.
# Whole copies of the world: eval-depth finds the split in the world's splits/ folder.
cp -r world world_nan
SCAN=$(find world_nan/raw -name '*.bin' | sort | head -1)
python3 - "$SCAN" <<'EOF'
import struct, sys
b = bytearray(open(sys.argv[1], "rb").read())
b[16:20] = struct.pack("<f", float("nan"))
open(sys.argv[1], "wb").write(bytes(b))
EOF
cp -r world world_ro
touch plain_file

echo "# vo hostile inputs"
echo
echo "vo: \`$VO\` ($("$VO" --version 2>&1)); scratch: \`$S\`; $(date -u +%Y-%m-%dT%H:%MZ)"
echo
echo "| # | command / input | exit | first stderr line | verdict |"
echo "|---|---|---|---|---|"

# ---------------------------------------------------------------- eval-pose: pose files
for f in p/*.txt; do
    name=$(basename "$f" .txt)
    case $name in
        good | bom | crlf | trailing_ws | no_final_newline | tabs | idx13 | plus_sign | denormal | huge_t | straight_line | tum_good | tum_comment | comment | long | duplicate_line)
            expect=any ;;
        *) expect=fail ;;
    esac
    case_vo "$expect" "eval-pose --gt GT --pred $name.txt" eval-pose --gt "$GT" --pred "$f"
done
for name in empty binary nan non_ortho bom crlf tum_decreasing; do
    case_vo "$([ "$name" = bom ] || [ "$name" = crlf ] && echo any || echo fail)" \
        "eval-pose --gt $name.txt --pred GT" eval-pose --gt "p/$name.txt" --pred "$GT"
done
case_vo fail "eval-pose --gt (missing file)" eval-pose --gt nope.txt --pred "$GT"
case_vo fail "eval-pose --gt DIR" eval-pose --gt p --pred "$GT"
case_vo fail "eval-pose --gt /dev/null" eval-pose --gt /dev/null --pred "$GT"
case_vo fail "eval-pose --pred missing" eval-pose --gt "$GT"
case_vo fail "eval-pose (no arguments)" eval-pose
case_vo fail "eval-pose --format tum on KITTI files" eval-pose --gt "$GT" --pred "$GT" --format tum

# ---------------------------------------------------------------- eval-pose: flags
for a in "--rpe-delta -1" "--rpe-delta 0" "--rpe-delta nan" "--rpe-delta inf" "--rpe-delta 1e30" \
    "--rpe-delta abc" "--rpe-delta 0.5" "--snippet-len 0" "--snippet-len 1" "--snippet-len -3" \
    "--align bogus" "--format bogus" "--rpe-unit bogus" "--bogus-flag"; do
    # shellcheck disable=SC2086
    case_vo fail "eval-pose GT GT $a" eval-pose --gt "$GT" --pred "$GT" $a
done
case_vo any "eval-pose GT GT --snippet-len 99999 (reported as n/a over 0 windows)" eval-pose --gt "$GT" --pred "$GT" --snippet-len 99999
case_vo fail "eval-pose --json = --gt (overwrite an input)" eval-pose --gt p/good.txt --pred "$GT" --json p/good.txt
case_vo fail "eval-pose --json DIR" eval-pose --gt "$GT" --pred "$GT" --json p
case_vo any "eval-pose --json in a missing dir (created, as RUN/eval/ is: issue 19)" eval-pose --gt "$GT" --pred "$GT" --json no/such/dir/x.json
case_vo fail "eval-pose --json under a file" eval-pose --gt "$GT" --pred "$GT" --json plain_file/x.json
case_vo fail "eval-pose --json /proc/version (not writable)" eval-pose --gt "$GT" --pred "$GT" --json /proc/version
case_sh fail "eval-pose GT GT > /dev/full" '$VO eval-pose --gt '"$GT"' --pred '"$GT"' >/dev/full'
case_sh fail "eval-pose GT GT into a pipe whose reader is gone (EPIPE: exit 1, no message)" 'python3 -c "import os, subprocess, sys; r, w = os.pipe(); os.close(r); sys.exit(subprocess.call(sys.argv[1:], stdout=w))" $VO eval-pose --gt '"$GT"' --pred '"$GT"
case_sh fail "eval-pose with RUST_BACKTRACE=1 (missing file)" 'RUST_BACKTRACE=1 RUST_LIB_BACKTRACE=1 $VO eval-pose --gt nope --pred nope'
case_vo fail "eval-pose --checkpoint RUN --data ODOM --seq 99" eval-pose --checkpoint "$RUN" --data "$ODOM" --seq 99
case_vo fail "eval-pose --checkpoint RUN --data missing --seq 09" eval-pose --checkpoint "$RUN" --data nope --seq 09
case_vo fail "eval-pose --checkpoint RUN --steps -1" eval-pose --checkpoint "$RUN" --data "$ODOM" --seq 09 --steps -1

# ---------------------------------------------------------------- checkpoints and config.json
for r in r_state_trunc r_state_empty r_model_trunc r_model_zero r_model_random r_no_model r_no_ckpt; do
    case_vo fail "export-trajectory --checkpoint $r" export-trajectory --checkpoint "$r" --data "$ODOM" --seq 09 --out "x_$r.txt"
done
for v in height_str height_neg height_zero no_model frames_4 width_mult_nan arch_bogus not_json; do
    case_vo fail "infer --checkpoint w/$v/model.safetensors (config.json: $v)" infer --images frames --checkpoint "w/$v/model.safetensors" --out "o_$v"
done
case_vo any "infer --checkpoint w/bom (config.json with a BOM)" infer --images frames --checkpoint w/bom/model.safetensors --out o_bom
case_vo fail "infer --checkpoint w/model.safetensors (no config)" infer --images frames --checkpoint w/model.safetensors --out o_nocfg
case_vo fail "infer --checkpoint run/config.json (not weights)" infer --images frames --checkpoint run/config.json --out o_x
case_vo fail "infer --checkpoint (missing)" infer --images frames --checkpoint nope --out o_x

# ---------------------------------------------------------------- infer: images, sizes, calibration
case_vo any "infer frames (valid, fixture model)" infer --images frames --checkpoint "$RUN" --out o_ok
case_vo any "infer --images frames_one (one frame: depth only, a note says no poses)" infer --images frames_one --checkpoint "$RUN" --out o_one
for d in frames_mixed frames_empty frames_trunc frames_text nope plain_file; do
    case_vo fail "infer --images $d" infer --images "$d" --checkpoint "$RUN" --out "o_$d"
done
case_vo any "infer frames --width 17 (odd size: the networks take it)" infer --images frames --checkpoint "$RUN" --out o_w17 --width 17
case_vo any "infer --images frames_gray (grayscale PNG)" infer --images frames_gray --checkpoint "$RUN" --out o_gray
mkdir -p frames_huge && cp huge_header.png frames_huge/000000.png && cp huge_header.png frames_huge/000001.png
case_vo fail "infer --images (PNG header 100000×100000)" infer --images frames_huge --checkpoint "$RUN" --out o_huge
for a in "--height 0" "--height 15" "--height -64" "--height abc" "--height 40000 --width 40000" \
    "--height 16384 --width 16384" "--steps 0" "--steps -1" "--batch-size 0" "--pairs bogus" \
    "--intrinsics a,b" "--intrinsics 0,0,0,0" "--intrinsics 1,2,3" "--intrinsics nan,1,1,1" \
    "--intrinsics -5,5,5,5" "--intrinsics 1e309,1,1,1"; do
    # shellcheck disable=SC2086
    case_vo fail "infer frames $a" infer --images frames --checkpoint "$RUN" --out o_flags $a
done
for f in c/*.txt; do
    name=$(basename "$f" .txt)
    case $name in good | bom | crlf) expect=any ;; *) expect=fail ;; esac
    case_vo "$expect" "infer --calib $name.txt" infer --images frames --checkpoint "$RUN" --calib "$f" --out "o_c_$name"
done
case_vo any "infer --out = the image folder (outputs go to its depth/ and disp/; no image is touched)" infer --images frames --checkpoint "$RUN" --out frames
case_vo fail "infer --out under a file" infer --images frames --checkpoint "$RUN" --out plain_file/x
case_sh fail "infer > /dev/full" '$VO infer --images frames --checkpoint '"$RUN"' --out o_full >/dev/full'

# ---------------------------------------------------------------- eval-depth
for f in n/*.npy; do
    case_vo fail "eval-depth --pred-depth $(basename "$f")" eval-depth --data "$RAW" --pred-depth "$f" --cache-dir cache
done
case_vo any "eval-depth --checkpoint RUN (valid)" eval-depth --data "$RAW" --checkpoint "$RUN" --cache-dir cache
case_vo fail "eval-depth on a raw world with a NaN velodyne point" eval-depth --data world_nan/raw --checkpoint "$RUN"
case_vo fail "eval-depth --cache-dir under a file (read-only dataset)" eval-depth --data "$RAW" --checkpoint "$RUN" --cache-dir plain_file/cache
chmod -R a-w world_ro
case_vo any "eval-depth on a chmod a-w dataset (root may still write)" eval-depth --data world_ro/raw --checkpoint "$RUN"
chmod -R u+w world_ro
case_vo fail "eval-depth --split bogus" eval-depth --data "$RAW" --checkpoint "$RUN" --split bogus
case_vo fail "eval-depth --split-file missing" eval-depth --data "$RAW" --checkpoint "$RUN" --split-file nope.txt
printf 'garbage line\n' >bad_split.txt
case_vo fail "eval-depth --split-file garbage" eval-depth --data "$RAW" --checkpoint "$RUN" --split-file bad_split.txt
: >empty_split.txt
case_vo fail "eval-depth --split-file empty" eval-depth --data "$RAW" --checkpoint "$RUN" --split-file empty_split.txt
case_vo fail "eval-depth --batch-size 0" eval-depth --data "$RAW" --checkpoint "$RUN" --batch-size 0
case_vo fail "eval-depth --data missing" eval-depth --data nope --checkpoint "$RUN"
case_vo fail "eval-depth --json = checkpoint weights" eval-depth --data "$RAW" --checkpoint "$RUN" --json run/checkpoint/model.safetensors

# ---------------------------------------------------------------- export-trajectory
for a in "--seq 99" "--format bogus" "--steps 0" "--steps -2" "--pairs bogus" "--plot x.jpg" "--out plain_file/x.txt"; do
    # shellcheck disable=SC2086
    case_vo fail "export-trajectory $a" export-trajectory --checkpoint "$RUN" --data "$ODOM" --seq 09 $a
done
case_vo fail "export-trajectory --out = GT poses" export-trajectory --checkpoint "$RUN" --data "$ODOM" --seq 09 --out "$GT"
case_vo any "export-trajectory --steps 6 --format tum (round trip below)" export-trajectory --checkpoint "$RUN" --data "$ODOM" --seq 09 --steps 6 --format tum --out r6.tum.txt
case_vo any "eval-pose --gt r6.tum.txt --pred r6.tum.txt (vo reads what it wrote)" eval-pose --gt r6.tum.txt --pred r6.tum.txt
case_vo any "export-trajectory --steps 6 --pairs nearest" export-trajectory --checkpoint "$RUN" --data "$ODOM" --seq 09 --steps 6 --pairs nearest --out r6.txt
case_vo any "eval-pose --gt GT --pred r6.txt" eval-pose --gt "$GT" --pred r6.txt

# ---------------------------------------------------------------- synth
# Each case gives its flags once (clap refuses a flag given twice, which would hide the check).
for a in "--out s_x --preset bogus" "--preset tiny --out plain_file/x" "--preset tiny --out /proc/x" \
    "--preset tiny --out s_x --seed -1" "--preset tiny --out s_x --seed abc" \
    "--preset tiny --out s_x --seed 1e3"; do
    # shellcheck disable=SC2086
    case_vo fail "synth $a" synth --quiet $a
done
case_vo fail "synth (no --out)" synth
case_sh fail "synth --help > /dev/full" '$VO synth --help >/dev/full'
case_sh fail "--version > /dev/full" '$VO --version >/dev/full'
case_sh fail "synth --preset tiny > /dev/full" '$VO synth --preset tiny --quiet --out s_full >/dev/full'

# ---------------------------------------------------------------- train
T=(train --data "$S/world" --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0)
for a in "--steps -1" "--steps abc" "--batch-size 0" "--height 8" "--height 40000 --width 40000" \
    "--lr nan" "--lr -1" "--lr inf" "--frames 4" "--frames 2" "--frames 0" "--reest-steps 0" \
    "--width-mult 0" "--width-mult -1" "--loss-scales 0" "--loss-scales 9" "--lr-schedule bogus" \
    "--lr-schedule cosine:2:0" "--train-seqs 99" "--validation-seq 99" "--static-list nope.txt" \
    "--static-motion -1" "--nan-patience 0" "--checkpoint-minutes -1" "--workers -1" "--depth-arch vgg99"; do
    # shellcheck disable=SC2086
    case_vo fail "train $a" "${T[@]}" --out "tr_$N" --steps 1 $a
done
for f in t/*.json; do
    name=$(basename "$f" .json)
    case_vo "$([ "$name" = bom ] && echo any || echo fail)" "train --config $name.json" "${T[@]}" --out "tc_$name" --steps 1 --config "$f"
done
case_vo fail "train --config missing" "${T[@]}" --out tc_missing --config nope.json
case_vo fail "train --data missing" train --data nope --preset tiny --quiet --out td_missing --steps 1
mkdir -p empty_data
case_vo fail "train --data EMPTY_DIR" train --data empty_data --preset tiny --quiet --out td_empty --steps 1
case_vo fail "train --out plain_file/x" "${T[@]}" --out plain_file/x --steps 1
case_vo fail "train --out = a checkpointed run" "${T[@]}" --out "$RUN" --steps 1
for r in r_state_trunc r_state_empty r_model_trunc r_no_ckpt r_metrics_missing; do
    case_vo fail "train --resume $r" train --resume "$r" --steps 4 --quiet
done
for r in r_metrics_torn r_validation_torn; do
    case_vo any "train --resume $r (torn log: warn and truncate)" train --resume "$r" --steps 4 --quiet
done
case_vo fail "train --resume missing" train --resume nope --quiet
case_vo fail "train --resume RUN --lr 0.1 (only --steps)" train --resume "$RUN" --lr 0.1 --quiet
case_sh any "train: SIGINT at 2 s, then --resume" '
    $VO train --data '"$S"'/world --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0 --out sig_int --steps 400 & p=$!
    sleep 2; kill -INT $p; wait $p; rc=$?; echo "first run exit $rc" >&2
    [ $rc = 130 ] || exit 1
    $VO train --resume sig_int --steps 400 --quiet >/dev/null & q=$!
    sleep 3; kill -INT $q; wait $q; rc=$?; echo "resumed run stopped by SIGINT: exit $rc" >&2; [ $rc = 130 ]'
case_sh any "train: SIGTERM at 2 s (exit 143)" '
    $VO train --data '"$S"'/world --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0 --out sig_term --steps 400 & p=$!
    sleep 2; kill -TERM $p; wait $p; rc=$?; echo "exit $rc" >&2; [ $rc = 143 ]'
case_sh any "train: kill -9 at 3 s, then --resume continues" '
    $VO train --data '"$S"'/world --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0 --checkpoint-every 1 --out sig_kill --steps 400 & p=$!
    sleep 3; kill -9 $p; wait $p; echo "killed: $?" >&2
    $VO train --resume sig_kill --steps 400 --quiet >/dev/null & q=$!
    sleep 3; kill -INT $q; wait $q; rc=$?; echo "resumed run stopped by SIGINT: exit $rc" >&2; [ $rc = 130 ]'
case_sh fail "train: a second train on a locked run dir" '
    $VO train --data '"$S"'/world --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0 --out locked --steps 400 & p=$!
    sleep 2; $VO train --resume locked --steps 401 --quiet; rc=$?; kill -9 $p; wait $p 2>/dev/null; exit $rc'

# --device and data-parallel workers (issue 23); the batch of the tiny preset is 4.
for a in "--device cuda" "--device gpu" "--device cuda:x" "--device cuda:-1" "--device cuda:+1" \
    "--world-size 0" "--world-size 3" "--world-size 2 --rank 2 --rendezvous rdv_f" \
    "--world-size 2 --rank 1" "--rank 0" \
    "--world-size 2 --rank 0 --rendezvous rdv_f --peer-timeout -1" \
    "--world-size 2 --rank 0 --rendezvous rdv_f --peer-timeout nan" \
    "--world-size 2 --device cuda:1"; do
    # shellcheck disable=SC2086
    case_vo fail "train $a" "${T[@]}" --out "tw_$N" --steps 1 $a
done
case_vo any "train --world-size 2 --rendezvous rdv_f (valid: the launcher's workers meet at rdv_f)" \
    "${T[@]}" --out tw_launch_file --steps 1 --world-size 2 --rendezvous rdv_f
case_vo fail "train --world-size 2 --rank 1 --rendezvous 127.0.0.1:9 (no rank 0; 3 s timeout)" \
    "${T[@]}" --out tw_alone --steps 1 --world-size 2 --rank 1 --rendezvous 127.0.0.1:9 --peer-timeout 3
case_vo fail "train --world-size 2 --rank 0 --rendezvous rdv_alone (no rank 1; 3 s timeout)" \
    "${T[@]}" --out tw_alone0 --steps 1 --world-size 2 --rank 0 --rendezvous rdv_alone --peer-timeout 3
case_sh fail "train: two workers by hand, rank 1 killed -9 at 3 s (rank 0 must fail naming it)" '
    port=$(python3 -c "import socket; s=socket.socket(); s.bind((\"127.0.0.1\", 0)); print(s.getsockname()[1])")
    args="train --data '"$S"'/world --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0 --steps 4000 --world-size 2 --rendezvous 127.0.0.1:$port --peer-timeout 30"
    $VO $args --rank 0 --out dp_kill & p=$!
    sleep 0.5; $VO $args --rank 1 --out dp_kill >/dev/null & q=$!
    sleep 3; kill -9 $q; wait $p; rc=$?; echo "rank 0 exit $rc" >&2; exit $rc'
case_sh fail "train: launcher, 2 workers, then --resume with --world-size 1" '
    $VO train --data '"$S"'/world --preset tiny --width-mult 0.03125 --quiet --checkpoint-minutes 0 --steps 1 --world-size 2 --out dp_two >/dev/null || exit 0
    $VO train --resume dp_two --steps 2 --quiet'
for c in "eval-pose --seq 09 --data $ODOM --checkpoint $RUN --device cuda" \
    "infer --images $ODOM/sequences/09/image_2 --checkpoint $RUN --device cuda --out inf_cuda" \
    "bench --preset tiny --skip-loader --device cuda" "eval-depth --data $RAW --checkpoint $RUN --device cuda"; do
    # shellcheck disable=SC2086
    case_vo fail "$c" $c
done

# ---------------------------------------------------------------- report
"$VO" eval-pose --gt "$GT" --pred "$GT" --json ep.json >/dev/null 2>&1
printf '' >rep_empty.json
head -c 500 /dev/urandom >rep_binary.json
printf '{"kind": "nothing"}\n' >rep_wrong.json
printf '{"ate": {"rmse": "abc"}}\n' >rep_badfield.json
head -c 40 ep.json >rep_trunc.json
case_vo any "report r_no_ckpt (a run without its checkpoint: its logs are reported)" report r_no_ckpt
for f in rep_empty.json rep_binary.json rep_wrong.json rep_badfield.json rep_trunc.json nope.json empty_data; do
    case_vo fail "report $f" report "$f"
done
case_vo any "report ep.json RUN (valid)" report ep.json "$RUN"
case_vo fail "report (no inputs)" report
case_vo fail "report ep.json --json ep.json (overwrite its input)" report ep.json --json ep.json
case_sh fail "report ep.json > /dev/full" '$VO report ep.json >/dev/full'

# ---------------------------------------------------------------- bench and top level
# Each case gives its flag once (clap refuses a flag given twice, which would hide the check).
for a in "--preset bogus --iters 1" "--preset tiny --iters 0" "--preset tiny --iters -1" \
    "--preset tiny --iters 1 --threads 0" "--preset tiny --iters 1 --threads -2"; do
    # shellcheck disable=SC2086
    case_vo fail "bench --skip-loader --warmup 0 $a" bench --skip-loader --warmup 0 $a
done
case_vo fail "bench --skip-loader --data DIR (the flags conflict)" bench --skip-loader --data "$ODOM"
case_vo fail "bench --preset tiny --data nope" bench --preset tiny --iters 1 --warmup 0 --data nope
case_vo fail "vo (no subcommand)" 
case_vo fail "vo bogus-subcommand" bogus-subcommand
case_vo fail "vo --bogus" --bogus

echo
summary=""
for v in ok PANIC SILENT-0 HANG; do
    summary+="$v ${COUNT[$v]:-0}, "
done
echo "$N cases: ${summary%, }."
