#!/usr/bin/env bash
# Install dpges into a local virtual environment (./.venv, or $DPGES_VENV).
#
#   bash scripts/install.sh          # runtime
#   bash scripts/install.sh --test   # runtime + test tools
#
# System packages: headless OpenGL (Mesa EGL/GL) and a C++ compiler for the kernels.
# As root they are installed with apt-get; otherwise the script names what is missing.
# The venv is reused when it exists, so torch (large) is downloaded once per environment.
set -euo pipefail
cd "$(dirname "$0")/.."

extras=""
sys_args=()
for arg in "$@"; do
  case "$arg" in
    --test) extras="[test]"; sys_args=(--test) ;;
    *) echo "usage: $0 [--test]" >&2; exit 2 ;;
  esac
done

bash scripts/install_system_deps.sh "${sys_args[@]}"

venv="${DPGES_VENV:-.venv}"
py="${PYTHON:-python3}"
if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "dpges needs Python >= 3.11 (found: $("$py" --version 2>&1)). Set PYTHON=/path/to/python3.11." >&2
  exit 1
fi
if [ ! -x "$venv/bin/python" ]; then
  echo "== creating virtual environment $venv"
  "$py" -m venv "$venv"
fi
if [ "$venv" != ".venv" ] && [ ! -e .venv ]; then ln -s "$venv" .venv; fi
"$venv/bin/python" -m pip install -q --upgrade pip
echo "== installing dpges$extras and its dependencies (torch is large: the first time takes a few minutes)"
start=$(date +%s)
"$venv/bin/python" -m pip install -q -e ".$extras"
echo "== installed in $(( $(date +%s) - start )) s; the command is $venv/bin/dpges"
