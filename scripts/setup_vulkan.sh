#!/usr/bin/env bash
# Make SAPIEN (ManiSkill3's renderer) find a Vulkan device on a machine without a GPU.
#
# Debian 12's Mesa 22.3 lavapipe lacks VK_KHR_external_semaphore_fd, so SAPIEN reports "failed to
# find a rendering device"; Mesa 25 from bookworm-backports works (llvmpipe, CPU rendering).
# Idempotent: does nothing when a device already renders. Needs root for apt (CI runs as root).
set -euo pipefail
PY=${1:-.venv/bin/python}

can_render() {
  "$PY" - <<'PY' >/dev/null 2>&1
import sapien
sapien.render.get_device_summary()
PY
}

if can_render; then
  echo "setup_vulkan: a Vulkan device renders; nothing to install"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "setup_vulkan: no Vulkan device renders and this is not root." >&2
  echo "  Install Mesa >= 25 Vulkan drivers (Debian 12: apt-get install -t bookworm-backports" >&2
  echo "  mesa-vulkan-drivers libvulkan1), then re-run." >&2
  exit 1
fi
. /etc/os-release
if [ "${VERSION_CODENAME:-}" = bookworm ]; then
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    cat > /etc/apt/sources.list.d/bookworm-backports.sources <<SRC
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports \
    mesa-vulkan-drivers libvulkan1 >/dev/null
else
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
fi
if can_render; then
  echo "setup_vulkan: CPU Vulkan (Mesa llvmpipe) installed; SAPIEN renders"
else
  echo "setup_vulkan: installed Mesa Vulkan drivers but SAPIEN still finds no device" >&2
  exit 1
fi
