#!/usr/bin/env bash
# Download the KITTI data `vo` trains and evaluates on (docs/protocols.md §6):
#   - KITTI odometry: colour images, calibration, GT poses   -> TARGET/odometry/dataset/{sequences,poses}
#   - KITTI raw drives (Eigen test scenes, a list, or all)  -> TARGET/raw/DATE/DATE_drive_DDDD_sync
#     with each date's calibration                           -> TARGET/raw/DATE/calib_*.txt
#   - split files (Eigen test list/scenes, static frames)    -> TARGET/splits/
# Downloads resume (curl -C - / wget -c); finished archives are stamped and skipped on a rerun.
set -euo pipefail

KITTI_BASE="https://s3.eu-central-1.amazonaws.com/avg-kitti"
SPLITS_BASE="https://raw.githubusercontent.com/tinghuiz/SfMLearner/master/data/kitti"
ALL_DRIVES_URL="https://raw.githubusercontent.com/nianticlabs/monodepth2/master/splits/kitti_archives_to_download.txt"

usage() {
    cat <<'USAGE'
Usage: scripts/fetch_kitti.sh [options] TARGET_DIR

Downloads KITTI odometry (colour + calib + poses), KITTI raw drives and the split files
into TARGET_DIR. Re-running resumes partial downloads and skips finished archives.

Options:
  --odometry / --no-odometry   fetch the odometry benchmark (default: yes, ~65 GB colour images)
  --raw eigen|all|none|FILE    raw drives to fetch (default: eigen = the 28 Eigen test scenes;
                               all = every raw drive, ~175 GB; FILE = one DATE_drive_DDDD per line)
  --no-splits                  do not fetch the split files
  --checksums FILE             verify archives against a `sha256sum` file (KITTI publishes no
                               checksums; every zip is always tested with `unzip -t`)
  --keep-zips                  keep archives after extraction (default: delete)
  --dry-run                    print what would be downloaded, download nothing
  -h, --help                   show this help

Layout afterwards (pass these to `vo`):
  TARGET_DIR/odometry/dataset    odometry root (sequences/XX/image_2, calib.txt, times.txt; poses/XX.txt)
  TARGET_DIR/raw                 raw root (DATE/DATE_drive_DDDD_sync/..., DATE/calib_*.txt)
  TARGET_DIR/splits              test_files_eigen.txt, test_scenes_eigen.txt, static_frames.txt
USAGE
}

ODOMETRY=1
RAW=eigen
SPLITS=1
CHECKSUMS=""
KEEP=0
DRY=0
TARGET=""

while [[ $# -gt 0 ]]; do
    case "$1" in
        -h|--help) usage; exit 0 ;;
        --odometry) ODOMETRY=1 ;;
        --no-odometry) ODOMETRY=0 ;;
        --raw) RAW="${2:?--raw needs eigen, all, none or a file}"; shift ;;
        --no-splits) SPLITS=0 ;;
        --checksums) CHECKSUMS="${2:?--checksums needs a file}"; shift ;;
        --keep-zips) KEEP=1 ;;
        --dry-run) DRY=1 ;;
        -*) echo "error: unknown option $1 (see --help)" >&2; exit 2 ;;
        *) [[ -z "$TARGET" ]] || { echo "error: more than one TARGET_DIR" >&2; exit 2; }
           TARGET="$1" ;;
    esac
    shift
done
[[ -n "$TARGET" ]] || { usage >&2; exit 2; }
if [[ -n "$CHECKSUMS" && ! -f "$CHECKSUMS" ]]; then
    echo "error: checksum file $CHECKSUMS not found" >&2; exit 2
fi

need() { command -v "$1" >/dev/null 2>&1 || { echo "error: '$1' is required" >&2; exit 1; }; }
need unzip
if command -v curl >/dev/null 2>&1; then FETCHER=curl
elif command -v wget >/dev/null 2>&1; then FETCHER=wget
else echo "error: curl or wget is required" >&2; exit 1; fi

mkdir -p "$TARGET"
TARGET="$(cd "$TARGET" && pwd)"

# download URL FILE: resumable; retries a few times on network errors.
download() {
    local url="$1" out="$2"
    if [[ $DRY -eq 1 ]]; then echo "would fetch $url"; return 0; fi
    mkdir -p "$(dirname "$out")"
    echo "fetching $url"
    local try
    for try in 1 2 3; do
        if [[ $FETCHER == curl ]]; then
            curl -fL --retry 3 -C - -o "$out" "$url" && return 0
        else
            wget -c -O "$out" "$url" && return 0
        fi
        echo "  retrying ($try) ..." >&2
        sleep 5
    done
    echo "error: could not download $url" >&2
    return 1
}

# verify FILE: sha256 when listed in the checksum file, and always a zip integrity test.
verify() {
    local f="$1" name
    name="$(basename "$f")"
    if [[ -n "$CHECKSUMS" ]]; then
        local want
        want="$(awk -v n="$name" '{ sub(/^\*/, "", $2) } $2 == n { print $1 }' "$CHECKSUMS")"
        if [[ -n "$want" ]]; then
            local got
            got="$(sha256sum "$f" | awk '{print $1}')"
            if [[ "$got" != "$want" ]]; then
                echo "error: checksum mismatch for $f (got $got, want $want); delete it and rerun" >&2
                return 1
            fi
            echo "  sha256 ok"
        fi
    fi
    unzip -tq "$f" >/dev/null || { echo "error: $f is not a complete zip; rerun to resume" >&2; return 1; }
}

# fetch_zip URL DEST_DIR: download, verify, extract into DEST_DIR, stamp as done.
fetch_zip() {
    local url="$1" dest="$2" name stamp zip
    name="$(basename "$url")"
    stamp="$dest/.done.$name"
    zip="$TARGET/downloads/$name"
    if [[ -f "$stamp" ]]; then echo "done already: $name"; return 0; fi
    download "$url" "$zip"
    [[ $DRY -eq 1 ]] && return 0
    verify "$zip"
    mkdir -p "$dest"
    unzip -oq "$zip" -d "$dest"
    touch "$stamp"
    [[ $KEEP -eq 1 ]] || rm -f "$zip"
}

if [[ $SPLITS -eq 1 ]]; then
    for f in test_files_eigen.txt test_scenes_eigen.txt static_frames.txt; do
        if [[ -s "$TARGET/splits/$f" ]]; then echo "done already: splits/$f"; continue; fi
        download "$SPLITS_BASE/$f" "$TARGET/splits/$f"
    done
fi

if [[ $ODOMETRY -eq 1 ]]; then
    for a in data_odometry_calib.zip data_odometry_poses.zip data_odometry_color.zip; do
        fetch_zip "$KITTI_BASE/$a" "$TARGET/odometry"
    done
fi

# The list of raw drives (DATE_drive_DDDD, one per line).
drives=()
case "$RAW" in
    none) ;;
    eigen)
        scenes="$TARGET/splits/test_scenes_eigen.txt"
        if [[ ! -s "$scenes" ]]; then download "$SPLITS_BASE/test_scenes_eigen.txt" "$scenes"; fi
        [[ $DRY -eq 1 && ! -s "$scenes" ]] || mapfile -t drives < <(grep -v '^\s*$' "$scenes")
        ;;
    all)
        list="$TARGET/downloads/kitti_archives_to_download.txt"
        download "$ALL_DRIVES_URL" "$list"
        if [[ -s "$list" ]]; then
            mapfile -t drives < <(grep -o '[0-9_]*_drive_[0-9]*' "$list" | sort -u)
        fi
        ;;
    *)
        [[ -f "$RAW" ]] || { echo "error: --raw: $RAW is not eigen, all, none or a file" >&2; exit 2; }
        mapfile -t drives < <(grep -v '^\s*$' "$RAW" | sed 's/_sync$//')
        ;;
esac

declare -A dates=()
for d in "${drives[@]}"; do
    d="${d%%[[:space:]]*}"
    [[ "$d" =~ ^[0-9]{4}_[0-9]{2}_[0-9]{2}_drive_[0-9]{4}$ ]] || {
        echo "error: '$d' is not a drive name like 2011_09_26_drive_0001" >&2; exit 2; }
    dates["${d:0:10}"]=1
    fetch_zip "$KITTI_BASE/raw_data/$d/${d}_sync.zip" "$TARGET/raw"
done
for date in "${!dates[@]}"; do
    fetch_zip "$KITTI_BASE/raw_data/${date}_calib.zip" "$TARGET/raw"
done

echo "finished: odometry root $TARGET/odometry/dataset, raw root $TARGET/raw, splits $TARGET/splits"
