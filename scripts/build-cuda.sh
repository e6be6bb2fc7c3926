#!/usr/bin/env bash
# Builds the release binaries with candle's CUDA backend (`--features cuda`) on a machine
# without a GPU, a driver or a system CUDA toolkit (docs/cuda.md says why each step is so):
#
#   scripts/build-cuda.sh                 # binaries in target/cuda/release/
#   scripts/build-cuda.sh --check         # cargo check of the feature only (what CI runs)
#   scripts/build-cuda.sh --runtime-libs  # also install cuBLAS, cuRAND and NVRTC into the venv
#   scripts/build-cuda.sh --bundle        # also pack the binaries a GPU check needs into
#                                         # target/cuda/bundle.tar.xz (about 19 MB)
#
# 1. The CUDA 13.0 toolkit from PyPI wheels into a venv of the project ($CUDA_VENV, default
#    .venv-cuda). CUDA 13 is the first series whose wheels carry the `nvcc` driver itself
#    (the cu12 `nvidia-cuda-nvcc-cu12` wheels hold ptxas and libnvvm only); 13.0 is its
#    oldest release, so its PTX (ISA 9.0) loads on every driver from R580 on.
# 2. A copy of candle-core and candle-kernels with two lines changed, patched in for this
#    build only: candle binds the CUDA libraries at link time, so a CUDA binary would not
#    even start on a machine without the driver, `device = "cpu"` included. The copy loads
#    them at run time instead (cudarc's `dynamic-loading`) and links the CUDA runtime
#    statically. The originals are checked by SHA-256 so a candle upgrade fails here loudly.
# 3. `cargo build --release` of the CLI and the stage binaries into their own target folder,
#    stripped, for compute capability $CUDA_COMPUTE_CAP (default 80). candle's kernels are
#    PTX, which the driver compiles forward: PTX for sm_80 runs on A100 (8.0), Orin (8.7)
#    and H100 (9.0), and 8.0 is the oldest with the bf16 instructions the kernels use.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

mode=build
runtime_libs=0
bundle=0
for arg in "$@"; do
    case "$arg" in
        --check) mode=check ;;
        --runtime-libs) runtime_libs=1 ;;
        --bundle) bundle=1 ;;
        -h | --help) sed -n '2,10p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "build-cuda.sh: unknown argument '$arg' (expected --check, --runtime-libs, --bundle)" >&2; exit 2 ;;
    esac
done

venv="${CUDA_VENV:-$root/.venv-cuda}"
target_dir="${CUDA_TARGET_DIR:-$root/target/cuda}"
export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-80}"
case "$CUDA_COMPUTE_CAP" in
    [0-9][0-9]) ;;
    *) echo "build-cuda.sh: CUDA_COMPUTE_CAP='$CUDA_COMPUTE_CAP' is not a capability such as 80, 87 or 90" >&2; exit 2 ;;
esac

# The toolkit: what compiling the kernels needs, and what running them on a GPU needs.
compile_wheels=(
    "nvidia-cuda-nvcc==13.0.88"
    "nvidia-nvvm==13.0.88"
    "nvidia-cuda-crt==13.0.88"
    "nvidia-cuda-runtime==13.0.96"
    "nvidia-cuda-cccl==13.0.85"
)
runtime_wheels=(
    "nvidia-cublas==13.0.2.14"
    "nvidia-curand==10.4.0.35"
    "nvidia-cuda-nvrtc==13.0.88"
)
if [ ! -x "$venv/bin/pip" ]; then
    echo "build-cuda.sh: creating $venv" >&2
    python3 -m venv "$venv"
fi
wheels=("${compile_wheels[@]}")
[ "$runtime_libs" = 1 ] && wheels+=("${runtime_wheels[@]}")
"$venv/bin/pip" install --quiet "${wheels[@]}"
cuda="$(echo "$venv"/lib/python3*/site-packages/nvidia/cu13)"
if [ ! -x "$cuda/bin/nvcc" ] || [ ! -f "$cuda/lib/libcudart_static.a" ]; then
    echo "build-cuda.sh: no nvcc or libcudart_static.a under $cuda after installing the wheels" >&2
    exit 1
fi
export CUDA_ROOT="$cuda" CUDA_PATH="$cuda" CUDA_HOME="$cuda" NVCC="$cuda/bin/nvcc"
export PATH="$cuda/bin:$PATH"
echo "build-cuda.sh: $("$NVCC" --version | tail -n 2 | head -n 1), compute capability $CUDA_COMPUTE_CAP" >&2

# The patched copies of candle-core and candle-kernels, at the versions Cargo.lock pins.
locked_version() {
    awk -v name="$1" '$0 == "name = \"" name "\"" { getline; gsub(/version = |"/, ""); print; exit }' Cargo.lock
}
cargo fetch --quiet
registry="${CARGO_HOME:-$HOME/.cargo}/registry/src"
patched="$target_dir/patched"
mkdir -p "$patched"
patch_crate() { # name, file, sha256 of the original file, python replacement expression
    local name="$1" file="$2" sha="$3" version src dst
    version="$(locked_version "$name")"
    src="$(ls -d "$registry"/*/"$name-$version" 2>/dev/null | head -n 1)"
    if [ -z "$src" ]; then
        echo "build-cuda.sh: $name $version is not in $registry after cargo fetch" >&2
        exit 1
    fi
    if ! echo "$sha  $src/$file" | sha256sum --check --status; then
        echo "build-cuda.sh: $src/$file is not the file this script patches (candle upgraded?):" \
            "re-derive the patch in scripts/build-cuda.sh and docs/cuda.md" >&2
        exit 1
    fi
    dst="$patched/$name-$version"
    # Made once: a fresh copy would have new file times and rebuild candle's kernels.
    stamp="$dst/.dualpath-patch"
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$sha $4 $5" ]; then
        echo "$dst"
        return
    fi
    rm -rf "$dst"
    cp -a "$src" "$dst"
    chmod -R u+w "$dst"
    python3 - "$dst/$file" "$4" "$5" <<'PY'
import sys
path, old, new = sys.argv[1], sys.argv[2].encode().decode("unicode_escape"), sys.argv[3].encode().decode("unicode_escape")
text = open(path).read()
if text.count(old) != 1:
    sys.exit(f"build-cuda.sh: expected one {old!r} in {path}, found {text.count(old)}")
open(path, "w").write(text.replace(old, new))
PY
    echo "$sha $4 $5" > "$stamp"
    echo "$dst"
}
core="$(patch_crate candle-core Cargo.toml \
    21c8c9f0801fa67c559dc96334f4b479240f4e8225542b09df5b591e2080c472 \
    '    "dynamic-linking",\n]' \
    '    "dynamic-loading",\n]')"
kernels="$(patch_crate candle-kernels build.rs \
    aab4cf3bf981980e3a907692138122d9a5e50c293de7e4813443f23132efb49e \
    '    println!("cargo:rustc-link-lib=dylib=cudart");' \
    '    println!("cargo:rustc-link-search=native={}/lib", env::var("CUDA_ROOT").expect("CUDA_ROOT"));\n    println!("cargo:rustc-link-lib=static=cudart_static");\n    println!("cargo:rustc-link-lib=dylib=dl");\n    println!("cargo:rustc-link-lib=dylib=rt");')"

# The patch rewrites Cargo.lock's candle entries, so cargo runs on a copy of the working tree
# (the files git tracks or does not ignore, their times kept, so rebuilds stay incremental):
# the project's own Cargo.lock is never touched, even by a cargo command run beside this one.
src_copy="$target_dir/src"
rm -rf "$src_copy"
mkdir -p "$src_copy"
git ls-files -z --cached --others --exclude-standard |
    tar --null --ignore-failed-read -T - -cf - 2>/dev/null | tar -C "$src_copy" -xf -
cd "$src_copy"
export CARGO_PROFILE_RELEASE_STRIP=true CARGO_PROFILE_RELEASE_DEBUG=false
args=(--release --target-dir "$target_dir" -p dualpath -p dualpath-services
    --features dualpath/cuda,dualpath-services/cuda
    --config "patch.crates-io.candle-core.path=\"$core\""
    --config "patch.crates-io.candle-kernels.path=\"$kernels\"")
start=$(date +%s)
cargo "$mode" "${args[@]}"
echo "build-cuda.sh: cargo $mode --features cuda took $(($(date +%s) - start)) s (load average $(cut -d' ' -f1-3 /proc/loadavg))" >&2
if [ "$mode" = build ]; then
    echo "build-cuda.sh: binaries in $target_dir/release:" >&2
    (cd "$target_dir/release" && ls -l dualpath dualpath-supervisor dualpath-preprocess dualpath-encoder \
        dualpath-arbiter dualpath-fast-decoder dualpath-slow-decoder dualpath-decoder | awk '{print "  " $5 "  " $9}') >&2
fi
if [ "$mode" = build ] && [ "$bundle" = 1 ]; then
    # The seven binaries differ little (the same kernels in each): xz's 64 MiB window packs
    # them into one binary's compressed size, small enough to carry to a GPU machine.
    (cd "$target_dir/release" && tar -cf - dualpath dualpath-preprocess dualpath-encoder dualpath-arbiter \
        dualpath-fast-decoder dualpath-slow-decoder dualpath-decoder) | xz -9 -T1 -c > "$target_dir/bundle.tar.xz"
    echo "build-cuda.sh: $(du -h "$target_dir/bundle.tar.xz" | cut -f1) in $target_dir/bundle.tar.xz" >&2
fi
