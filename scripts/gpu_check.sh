#!/usr/bin/env bash
# The GPU check, in one go (at most 8 minutes on one GPU): install the CUDA packages, then run every CUDA path of omgs
# and write the results to ONE JSON file, DIR/gpu_check.json (DIR: --out, else $OUT, else benchmarks/results).
#
#   bash scripts/gpu_check.sh                 on a CUDA machine: install, then the six steps (scripts/gpu_check.py)
#   bash scripts/gpu_check.sh --dry-run       here, on the CPU: no install, the same steps at tiny sizes (JSON to
#                                             --out / $OUT, else a temporary folder, never benchmarks/results)
#   bash scripts/gpu_check.sh --skip-install  on a CUDA machine whose environment already has torch + gsplat
#
# Install (recorded under "install" in the JSON, each part timed):
#   - a virtual environment (/tmp/omgs-gpu-venv, or $OMGS_GPU_VENV) with torch==2.13.0 from PyPI: on a Linux x86-64 host PyPI's
#     torch wheel is the CUDA build (it brings the CUDA runtime libraries as nvidia-* wheels);
#   - omgs itself with the server, gpu and dev extras (gsplat comes with the gpu extra);
#   - gsplat: PyPI has only the pure-Python wheel (gsplat-1.5.3-py3-none-any), which compiles its CUDA kernels on first
#     import (JIT, torch.utils.cpp_extension + ninja). Prebuilt wheels exist only on docs.gsplat.studio/whl and only
#     for torch <= 2.4, so none fits torch 2.13: the script compiles once, up front, for this GPU's architecture only
#     (TORCH_CUDA_ARCH_LIST from the device, MAX_JOBS = the cores), within GSPLAT_BUILD_TIMEOUT seconds (default 240).
#     It needs nvcc: the system's (CUDA_HOME, /usr/local/cuda) when present; the fallback is the nvcc and headers of
#     NVIDIA's PyPI wheels (nvidia-cuda-nvcc-cuXX, nvidia-cuda-runtime-cuXX, matching torch's CUDA) as CUDA_HOME.
#     If gsplat still cannot be built, the install record says why and the steps run anyway: the gsplat steps then
#     fail with that reason and the others (CUDA tests of MASt3R, the run, the server on the torch splatter) still run.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)

DRY=0
SKIP_INSTALL=0
OUT_DIR="${OUT:-}"
PASS=()
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1; shift ;;
    --skip-install) SKIP_INSTALL=1; shift ;;
    --out) OUT_DIR="$2"; shift 2 ;;
    --only|--budget) PASS+=("$1"); shift; while [ $# -gt 0 ] && [[ "$1" != --* ]]; do PASS+=("$1"); shift; done ;;
    -h|--help) sed -n 2,22p "$0"; exit 0 ;;
    *) echo "gpu_check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
T_START=$(date +%s)

if [ "$DRY" = 1 ]; then  # the dry run never writes the recorded results: $OUT / --out, else a temporary folder
  PY="${PYTHON:-python}"
  if [ -x "$ROOT/.venv/bin/python" ] && [ -z "${PYTHON:-}" ]; then PY="$ROOT/.venv/bin/python"; fi
  exec "$PY" scripts/gpu_check.py --dry-run ${OUT_DIR:+--out "$OUT_DIR"} ${PASS[@]+"${PASS[@]}"}
fi
OUT_DIR="${OUT_DIR:-$ROOT/benchmarks/results}"
mkdir -p "$OUT_DIR"

INSTALL_JSON="$OUT_DIR/.gpu_check_install.json"
VENV="${OMGS_GPU_VENV:-${TMPDIR:-/tmp}/omgs-gpu-venv}"
PY="$VENV/bin/python"
log() { echo "[gpu_check $(( $(date +%s) - T_START ))s] $*" >&2; }

# install record: key=value lines, turned into JSON at the end
REC="$OUT_DIR/.gpu_check_install.txt"
: > "$REC"
rec() { printf '%s\t%s\n' "$1" "$2" >> "$REC"; }
timed() {  # timed NAME CMD...: runs CMD, records NAME_s and NAME_rc
  local name=$1; shift
  local t0; t0=$(date +%s)
  "$@" > "$OUT_DIR/.install-$name.log" 2>&1
  local rc=$?
  rec "${name}_s" "$(( $(date +%s) - t0 ))"
  rec "${name}_rc" "$rc"
  if [ $rc != 0 ]; then rec "${name}_log_tail" "$(tail -c 1500 "$OUT_DIR/.install-$name.log" | tr '\t\n' '  ')"; fi
  return $rc
}

if [ "$SKIP_INSTALL" = 0 ]; then
  log "installing into $VENV"
  if [ ! -x "$PY" ] && ! timed venv python3 -m venv "$VENV"; then  # no venv module: the system python (fallback)
    log "python3 -m venv failed: installing into the system python3"
    PY=python3
    export PIP_BREAK_SYSTEM_PACKAGES=1
    rec venv_fallback "system python3"
  fi
  timed pip_upgrade "$PY" -m pip install -q --upgrade pip
  timed torch "$PY" -m pip install -q "torch==2.13.0"
  timed omgs "$PY" -m pip install -q -e ".[server,gpu,dev]"
  "$PY" - <<'EOF' >> "$REC" 2>/dev/null
import torch
print(f"torch_version\t{torch.__version__}")
print(f"torch_cuda\t{torch.version.cuda}")
print(f"cuda_available\t{torch.cuda.is_available()}")
if torch.cuda.is_available():
    p = torch.cuda.get_device_properties(0)
    print(f"gpu\t{p.name}")
    print(f"arch\t{p.major}.{p.minor}")
EOF
  ARCH=$(awk -F'\t' '$1=="arch"{print $2}' "$REC")
  TCUDA=$(awk -F'\t' '$1=="torch_cuda"{print $2}' "$REC")
  # nvcc for gsplat's JIT build: the system toolkit, else NVIDIA's PyPI wheels
  NVCC=""
  for c in "${CUDA_HOME:-}/bin/nvcc" /usr/local/cuda/bin/nvcc "$(command -v nvcc 2>/dev/null)"; do
    if [ -n "$c" ] && [ -x "$c" ]; then NVCC="$c"; break; fi
  done
  if [ -n "$NVCC" ]; then  # torch refuses to build extensions with an nvcc of another CUDA major version
    SYS_CUDA=$("$NVCC" --version | sed -n 's/.*release \([0-9.]*\).*/\1/p')
    rec nvcc_system "$NVCC ($SYS_CUDA)"
    if [ "${SYS_CUDA%%.*}" != "${TCUDA%%.*}" ]; then NVCC=""; fi
  fi
  if [ -n "$NVCC" ]; then
    export CUDA_HOME; CUDA_HOME=$(dirname "$(dirname "$NVCC")")
    rec nvcc "system: $NVCC"
  elif [ -n "$TCUDA" ] && [ "$TCUDA" != "None" ]; then
    MAJ=${TCUDA%%.*}
    log "no system nvcc: nvcc $TCUDA from PyPI (fallback)"
    timed nvcc_wheels "$PY" -m pip install -q "nvidia-cuda-nvcc-cu$MAJ==$TCUDA.*" "nvidia-cuda-runtime-cu$MAJ==$TCUDA.*" \
      || timed nvcc_wheels_unsuffixed "$PY" -m pip install -q "nvidia-cuda-nvcc==$TCUDA.*" "nvidia-cuda-runtime==$TCUDA.*"
    NV=$("$PY" -c "import nvidia, os; print(os.path.dirname(list(nvidia.__path__)[0] + '/x'))" 2>/dev/null)
    if [ -n "$NV" ] && [ -x "$NV/cuda_nvcc/bin/nvcc" ]; then
      CH="$VENV/cuda-home"
      mkdir -p "$CH/lib64"
      ln -sfn "$NV/cuda_nvcc/bin" "$CH/bin"
      ln -sfn "$NV/cuda_runtime/include" "$CH/include"
      for f in "$NV"/cuda_runtime/lib/*; do ln -sf "$f" "$CH/lib64/"; done
      [ -e "$CH/lib64/libcudart.so" ] || ln -sf "$(ls "$CH"/lib64/libcudart.so.* | head -1)" "$CH/lib64/libcudart.so"
      [ -d "$NV/cuda_nvcc/nvvm" ] && ln -sfn "$NV/cuda_nvcc/nvvm" "$CH/nvvm"
      export CUDA_HOME="$CH" PATH="$CH/bin:$PATH"
      rec nvcc "pypi wheels (fallback): $CH/bin/nvcc"
    else
      rec nvcc "none: nvidia-cuda-nvcc-cu$MAJ gave no nvcc"
    fi
  else
    rec nvcc "none: torch has no CUDA"
  fi
  log "building gsplat's CUDA kernels (arch ${ARCH:-?})"
  export TORCH_CUDA_ARCH_LIST="${ARCH:-9.0}" MAX_JOBS="${MAX_JOBS:-$(nproc)}"
  rec gsplat_arch "$TORCH_CUDA_ARCH_LIST"
  timed gsplat_build timeout "${GSPLAT_BUILD_TIMEOUT:-240}" "$PY" -c \
    "from gsplat.cuda._backend import _C; assert _C is not None, 'gsplat: no CUDA toolkit found'; print('ok')"
  rec gsplat_ok "$([ "$(awk -F'\t' '$1=="gsplat_build_rc"{print $2}' "$REC")" = 0 ] && echo true || echo false)"
else
  PY="${PYTHON:-python}"
  rec skipped "--skip-install"
fi
rec install_s "$(( $(date +%s) - T_START ))"
python3 - "$REC" "$INSTALL_JSON" <<'EOF'
import json, sys
out = {}
for line in open(sys.argv[1]):
    if "\t" in line:
        k, v = line.rstrip("\n").split("\t", 1)
        out[k] = int(v) if v.lstrip("-").isdigit() else {"true": True, "false": False}.get(v, v)
json.dump(out, open(sys.argv[2], "w"), indent=2)
EOF
ELAPSED=$(( $(date +%s) - T_START ))
BUDGET=$(( 470 - ELAPSED ))  # the steps get what the 8 minutes leave (10 s kept for writing)
[ $BUDGET -lt 60 ] && BUDGET=60
log "install done in ${ELAPSED}s; steps get ${BUDGET}s"
exec "$PY" scripts/gpu_check.py --out "$OUT_DIR" --install-json "$INSTALL_JSON" --budget "$BUDGET" ${PASS[@]+"${PASS[@]}"}
