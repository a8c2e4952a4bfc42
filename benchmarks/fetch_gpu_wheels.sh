#!/usr/bin/env bash
# Rebuilds benchmarks/gpu_wheels/ from benchmarks/gpu_wheels.txt, on a machine with PyPI access:
# the wheels benchmarks/gpu_check.sh installs, offline, on the GPU machine (CPython 3.12,
# manylinux x86_64). Each wheel is downloaded without its dependencies (the list is the
# closure already) and checked against its sha256; the one without a wheel on PyPI is built
# from its sdist, whose sha256 is checked instead.
#
#   bash benchmarks/fetch_gpu_wheels.sh            # fills benchmarks/gpu_wheels/
#   PYTHON=/path/to/python bash benchmarks/fetch_gpu_wheels.sh
#
# Any pip works: the target interpreter is named by --python-version and --platform.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
LIST="$ROOT/benchmarks/gpu_wheels.txt"
DEST="$ROOT/benchmarks/gpu_wheels"
PY="${PYTHON:-python3}"
TARGET=(--only-binary=:all: --python-version 3.12 --implementation cp --abi cp312
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64
  --platform manylinux_2_27_x86_64 --platform manylinux_2_28_x86_64
  --platform manylinux1_x86_64 --platform manylinux_2_5_x86_64)
mkdir -p "$DEST"
TMP="$(mktemp -d)"
trap 'rm -rf "$TMP"' EXIT

# "torchrl-0.15.0-cp312-...whl" -> "torchrl==0.15.0"
requirement() {
  local base=${1%.whl}
  local name=${base%%-*} rest=${base#*-}
  echo "${name}==${rest%%-*}"
}

check() {  # check FILE SHA256
  local got
  got=$(sha256sum "$1" | cut -d' ' -f1)
  if [[ $got != "$2" ]]; then
    echo "sha256 mismatch for $(basename "$1"): got $got, the list has $2" >&2
    return 1
  fi
}

status=0
while read -r file sha when source; do
  [[ -z ${file:-} || $file == \#* ]] && continue
  if [[ -f $DEST/$file ]] && [[ $source != pypi || $(sha256sum "$DEST/$file" | cut -d' ' -f1) == "$sha" ]]; then
    echo "have  $file"
    continue
  fi
  req=$(requirement "$file")
  case $source in
    pypi)
      echo "fetch $req"
      "$PY" -m pip download -q --no-deps "${TARGET[@]}" -d "$TMP/dl" "$req"
      if [[ ! -f $TMP/dl/$file ]]; then
        echo "pip did not download $file for $req (got: $(ls "$TMP/dl"))" >&2
        status=1
        continue
      fi
      check "$TMP/dl/$file" "$sha" || { status=1; continue; }
      mv "$TMP/dl/$file" "$DEST/"
      ;;
    sdist:*)
      IFS=: read -r _ sdist sdist_sha <<<"$source"
      echo "build $req from $sdist"
      "$PY" -m pip download -q --no-deps --no-binary=:all: -d "$TMP/sdist" "$req"
      check "$TMP/sdist/$sdist" "$sdist_sha" || { status=1; continue; }
      # A fixed timestamp makes the wheel's zip entries reproducible.
      SOURCE_DATE_EPOCH=315532800 "$PY" -m pip wheel -q --no-deps --no-cache-dir \
        -w "$TMP/built" "$TMP/sdist/$sdist"
      mv "$TMP/built/$file" "$DEST/"
      got=$(sha256sum "$DEST/$file" | cut -d' ' -f1)
      # Reproducible with the same build backend; a newer setuptools may change the bytes, so
      # gpu_check.sh checks only that this one is there.
      [[ $got == "$sha" ]] || echo "note: the built $file has sha256 $got (the list: $sha)"
      ;;
    *)
      echo "unknown source $source for $file" >&2
      status=1
      ;;
  esac
done <"$LIST"
du -sh "$DEST"
exit $status
