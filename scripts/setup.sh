#!/usr/bin/env bash
# Create (or refresh) the project's virtual environment in .venv and install the project into it;
# as root with apt, also the Debian packages some features and tests use. Sourced by the other
# scripts; running it alone just sets up.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
python="${PYTHON:-python3}"
if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))'; then
  echo "setup: Python 3.11 or newer is needed ($("$python" --version 2>&1) found); set PYTHON=..." >&2
  exit 2
fi

# Debian packages, each with how to tell it is there: docker-compose validates docker-compose.yml
# offline; mesa-vulkan-drivers is the software Vulkan driver the Rerun viewer renders with; xvfb is
# the screen a viewer window opens on in the tests, and the X client libraries are what the
# viewer's window loads; podman, runc and mmdebstrap run the compose file in containers, and
# iptables is what netavark sets up their network with (Debian's netavark does not depend on it)
# (scripts/compose-local.sh); iproute2 (ip) makes the emulated hosts of a [hosts] layout. Only what is missing is installed, only as root with apt
# (PLATOON_SYSTEM_PACKAGES=0 leaves the system alone); elsewhere the tests that need a package are
# skipped and name it. tests/system.py holds the same checks.
has_library() { { ldconfig -p 2>/dev/null || /sbin/ldconfig -p; } | grep -q "$1"; }
install_system_packages() {
  local missing=() library
  command -v docker-compose >/dev/null || missing+=(docker-compose)
  for tool in podman runc mmdebstrap iptables; do command -v "$tool" >/dev/null || missing+=("$tool"); done
  for tool in netavark aardvark-dns; do [ -x "/usr/lib/podman/$tool" ] || missing+=("$tool"); done
  command -v ip >/dev/null || missing+=(iproute2)
  compgen -G "/usr/share/vulkan/icd.d/*.json" >/dev/null || compgen -G "/etc/vulkan/icd.d/*.json" >/dev/null \
    || missing+=(mesa-vulkan-drivers)
  command -v Xvfb >/dev/null || missing+=(xvfb)
  for library in libX11-xcb.so.1:libx11-xcb1 libXcursor.so.1:libxcursor1 libXrandr.so.2:libxrandr2 \
                 libXi.so.6:libxi6 libxkbcommon-x11.so.0:libxkbcommon-x11-0; do
    has_library "${library%%:*}" || missing+=("${library##*:}")
  done
  [ ${#missing[@]} -gt 0 ] && [ "${PLATOON_SYSTEM_PACKAGES:-1}" != 0 ] || return 0
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
    echo "setup: ${missing[*]} not installed (that needs root and apt): the tests that need them are skipped" >&2
    return 0
  fi
  echo "setup: installing ${missing[*]} with apt-get" >&2
  if ! (apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
        apt-get install -y -qq --no-install-recommends "${missing[@]}") >"$root/.venv/apt.log" 2>&1; then
    echo "setup: could not install ${missing[*]} (see .venv/apt.log): the tests that need them are skipped" >&2
  fi
}

if [ ! -x "$root/.venv/bin/python" ]; then
  "$python" -m venv "$root/.venv"
fi
install_system_packages
# The project's own ranges (pyproject.toml), pinned to the versions it was tested with (requirements.lock).
stamp="$root/.venv/.installed"
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ] || [ "$root/requirements.lock" -nt "$stamp" ]; then
  "$root/.venv/bin/python" -m pip install --quiet --upgrade pip
  # SUMO (the sumo extra: libsumo, about 170 MB to download) where it installs and is not declined
  # (PLATOON_SUMO=0); elsewhere the SUMO plant's tests are skipped, naming libsumo.
  extras=dev
  if [ "${PLATOON_SUMO:-1}" != 0 ] && "$root/.venv/bin/python" -m pip install --quiet \
       --constraint "$root/requirements.lock" -e "$root[dev,sumo]" 2>"$root/.venv/sumo.log"; then
    extras=dev,sumo
  else
    [ "${PLATOON_SUMO:-1}" = 0 ] || echo "setup: libsumo did not install (see .venv/sumo.log): the SUMO tests are skipped" >&2
    "$root/.venv/bin/python" -m pip install --quiet --constraint "$root/requirements.lock" -e "$root[dev]"
  fi
  echo "$extras" > "$stamp"
fi
# The bytecode of the project's own modules, as pip writes it for the packages it installs: where
# writing it is off (PYTHONDONTWRITEBYTECODE, as on our CI machines), each of a platoon's processes
# compiled them again at its start (a second of a 32-vehicle start on 2 cores). Up-to-date files
# are skipped; an edited one is compiled again at import, as ever.
"$root/.venv/bin/python" -m compileall -q "$root/platoon" "$root/vehicle_agent" "$root/plant_sim" \
  "$root/platoon_logger" >/dev/null
export PATH="$root/.venv/bin:$PATH"
cd "$root"
