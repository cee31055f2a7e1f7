#!/usr/bin/env bash
# System packages dpges needs on Debian/Ubuntu:
#   libegl1 libgl1   headless OpenGL through Mesa (EGL), for `dpges synth` and the renderer
#   g++              compiles the C++ kernels on first use (torch.utils.cpp_extension)
#   xvfb             a virtual X display: `xvfb-run dpges view ...` without a screen, and the viewer's tests
#   xauth            needed by xvfb-run
#   libusb-1.0-0     loaded by the open3d-cpu wheel at import (`dpges mesh`, `dpges bench geometry`)
# With --test, also what the test suite uses:
#   glslang-tools    Khronos' GLSL compiler: checks the shaders as GL 3.3 and GLSL ES 3.00 (WebGL2)
#   chromium         the browser viewer's tests (WebGL2 on SwiftShader, driven by Playwright with
#                    this executable: no browser is ever downloaded)
# As root this installs them with apt-get; otherwise it prints the command to run.
set -euo pipefail
pkgs=(libegl1 libgl1 g++ xvfb xauth libusb-1.0-0)
for arg in "$@"; do
  case "$arg" in
    --test) pkgs+=(glslang-tools chromium) ;;
    *) echo "usage: $0 [--test]" >&2; exit 2 ;;
  esac
done
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  echo "== installing system packages: ${missing[*]}"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
else
  echo "dpges needs these system packages: ${missing[*]}" >&2
  echo "install them with:  sudo apt-get install -y --no-install-recommends ${missing[*]}" >&2
  exit 1
fi
